#!/usr/bin/env bash
# The TUM fr1/rpy figures at three rolling-shutter readouts (29, 30, 31 ms), rgbd and mono.
#
# A single run is deterministic but chaotic: a change far below anything visible (1e-3 px in
# the rectification map) can move mono by several millimetres. Judge a change that is not
# bit-identical by all six runs, not by one; three readouts can still mislead, so READOUTS
# widens the ensemble (examples of both in docs/experiments.md).
#
# Usage: [READOUTS="0.028 0.029 ..."] [MODES="rgbd"] tools/tum_ensemble.sh [DATA_DIR] [OUT_DIR]
# (after `cargo build --release`)
set -euo pipefail
cd "$(dirname "$0")/.."
data="${1:-${DENSA_DATA:-../shared/data}}/tum_rgbd_fr1_rpy"
out="${2:-out/tum_ensemble}"
mkdir -p "$out"
for mode in ${MODES:-rgbd mono}; do
  for readout in ${READOUTS:-0.029 0.030 0.031}; do
    cfg="$out/readout_$readout.toml"
    printf '[input]\nreadout_s = %s\n' "$readout" > "$cfg"
    dir="$out/$mode-$readout"
    ./target/release/densa run "$data" --format tum --mode "$mode" --stride 1 -q --backend cpu \
      --config "$cfg" --out "$dir" > /dev/null
    python3 - "$dir/summary.json" "$mode" "$readout" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
a = s["accuracy"]
print(f"{sys.argv[2]:>4} readout {sys.argv[3]} s: ATE {1e3 * a['ate_rmse_m']:.1f} mm "
      f"({a['alignment']}), rotation {a['rotation_rmse_deg_orientation_aligned']:.2f} deg, "
      f"{s['fps']:.1f} fps, tracked {s['tracked_frames']}/{s['frames']}")
PY
  done
done
