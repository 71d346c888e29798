#!/usr/bin/env bash
# The test command: installs what the tests need (lavapipe, onnxruntime) when missing, then
# runs the whole suite. GPU tests run on lavapipe; with DENSA_REQUIRE_GPU=1 a missing adapter
# fails them instead of skipping. With DENSA_REQUIRE_ORT=1 a missing ONNX Runtime fails the
# network tests. The dataset tests read DENSA_DATA (default ../shared/data); with
# DENSA_REQUIRE_DATA=1 a missing dataset fails them instead of skipping (as does a DENSA_DATA
# set explicitly). .ci/run sets all three. Extra arguments go to the test runner.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/test-env.sh
# Build the tests first: that also builds target/debug/densa (the CLI tests run it) with the
# test build's features, so `info` below does not build the dependencies a second time.
cargo test --no-run --quiet
# Show the adapter and ONNX Runtime the tests will use (the GPU tests run on it).
target/debug/densa info 2>/dev/null | grep -E "^(densa|backend|GPU adapter|ONNX)" || true
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --no-fail-fast "$@"
  cargo test --doc --quiet
else
  cargo test --no-fail-fast "$@"
fi
