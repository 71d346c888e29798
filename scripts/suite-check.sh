#!/usr/bin/env bash
# The accuracy check: builds the release binary and runs suites/ci.toml (short prefixes of the
# shared sequences, one per sensor mode) on the CPU backend; the batch fails when a job fails
# or breaks its bounds (ATE, rotation error, ATE against the still-camera ATE, every frame
# tracked), which a frozen or drifting estimate does. Reports in target/ci-suite/report.md.
# Reads DENSA_DATA (default ../shared/data). Extra arguments go to `densa batch`.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/test-env.sh
cargo build --release --quiet
out=target/ci-suite
# A fresh folder: every job runs with this build.
rm -rf "$out"
status=0
target/release/densa --backend cpu batch suites/ci.toml --out "$out" --jobs 2 "$@" || status=$?
cat "$out/report.md"
exit $status
