#!/usr/bin/env bash
# Installs what densa's tests need when it is missing, and exports the variables they read.
# Source it (`. scripts/test-env.sh`) or let scripts/test.sh do it.
#   - lavapipe (Mesa's CPU Vulkan driver) from apt, for the GPU tests;
#   - onnxruntime 1.31.1 from PyPI, for the network tests (ort loads it at run time).
# Nothing is downloaded at build or test time beyond these two packages.

ORT_VERSION=1.31.1

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null 2>&1; then sudo "$@"; else
    echo "test-env: need root (or sudo) to run: $*" >&2; return 1; fi
}

lvp_icd() { ls /usr/share/vulkan/icd.d/lvp_icd.*.json 2>/dev/null | head -n 1; }

if [ -z "$(lvp_icd)" ] || ! ldconfig -p 2>/dev/null | grep -q libvulkan.so.1; then
  echo "test-env: installing lavapipe (mesa-vulkan-drivers, libvulkan1)"
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    mesa-vulkan-drivers libvulkan1 >/dev/null
fi
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -n "$(lvp_icd)" ]; then
  export VK_DRIVER_FILES="$(lvp_icd)"
fi

ort_capi() {
  python3 -c "import importlib.util as u, os; s = u.find_spec('onnxruntime'); print(os.path.join(os.path.dirname(s.origin), 'capi') if s else '')" 2>/dev/null
}
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  capi="$(ort_capi)"
  if [ -z "$capi" ]; then
    echo "test-env: installing onnxruntime==${ORT_VERSION} (pip)"
    python3 -m pip install --quiet --disable-pip-version-check "onnxruntime==${ORT_VERSION}"
    capi="$(ort_capi)"
  fi
  lib="$(ls "$capi"/libonnxruntime.so* 2>/dev/null | sort | tail -n 1)"
  if [ -n "$lib" ]; then export ORT_DYLIB_PATH="$lib"; fi
fi

root_dir="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ -z "${DENSA_DATA:-}" ]; then
  if [ -d "$root_dir/../shared/data" ]; then
    export DENSA_DATA="$root_dir/../shared/data"
  else
    echo "test-env: no ../shared/data beside the checkout; the dataset tests will skip (set DENSA_DATA), or fail with DENSA_REQUIRE_DATA=1"
  fi
fi
echo "test-env: VK_DRIVER_FILES=${VK_DRIVER_FILES:-<unset>} ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-<unset>} DENSA_DATA=${DENSA_DATA:-<unset>} DENSA_REQUIRE_GPU=${DENSA_REQUIRE_GPU:-0} DENSA_REQUIRE_ORT=${DENSA_REQUIRE_ORT:-0} DENSA_REQUIRE_DATA=${DENSA_REQUIRE_DATA:-0}"
