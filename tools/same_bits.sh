#!/usr/bin/env bash
# Runs the same-bits set with two densa binaries (CPU backend) and compares every run's
# trajectory.tum, keyframes.tum and points.ply byte for byte: the check that a change which
# should not move any estimate (a restructuring, a speed-up) does not.
#
# Usage: tools/same_bits.sh BIN_BEFORE BIN_AFTER OUT_DIR   (DENSA_DATA: default ../shared/data)
# Exit status 0 when every file is identical.
set -u
[ $# -eq 3 ] || { echo "usage: $0 BIN_BEFORE BIN_AFTER OUT_DIR" >&2; exit 2; }
D=${DENSA_DATA:-../shared/data}
OUT=$3
mkdir -p "$OUT"
printf '[frontend]\nedges = "graph"\nkeyframe_thresh_px = 1.3\ninit_iters = 4\n' > "$OUT/graph.toml"
runs() {
  local bin=$1 out=$2
  run() { local name=$1; shift; "$bin" --backend cpu -q "$@" --out "$out/$name" > "$out/$name.log" 2>&1 || echo "$name: exit $?"; }
  mkdir -p "$out"
  for m in rgbd stereo mono prior; do run demo_$m demo --mode $m; done
  run demo_graph demo --mode stereo --frames 40 --config "$OUT/graph.toml"
  run rpy_rgbd run $D/tum_rgbd_fr1_rpy --format tum --mode rgbd --stride 1
  run rpy_mono run $D/tum_rgbd_fr1_rpy --format tum --mode mono --stride 1
  run rpy_prior run $D/tum_rgbd_fr1_rpy --format tum --mode prior --depth-model simulated --stride 1
  run rpy_review run $D/tum_rgbd_fr1_rpy --format tum --mode prior --depth-model simulated --prior-method review --stride 1
  run rpy_s2 run $D/tum_rgbd_fr1_rpy --format tum --mode rgbd
  run kitti_snippet run $D/kitti_odometry_snippet/KITTI_sequence_2 --format kitti --mode stereo
  run euroc run $D/euroc_v1_01_easy_micro --format euroc --mode stereo
  run xyz_rgbd run $D/tum_rgbd_fr1_xyz --format tum --mode rgbd --stride 1
  run xyz_mono run $D/tum_rgbd_fr1_xyz --format tum --mode mono --stride 1
  run kitti00 run $D/kitti_odometry_00_first100 --format kitti --mode stereo
}
runs "$1" "$OUT/before"
runs "$2" "$OUT/after"
same=0; diff=0
for d in "$OUT"/before/*/; do
  n=$(basename "$d")
  for f in trajectory.tum keyframes.tum points.ply; do
    if cmp -s "$OUT/before/$n/$f" "$OUT/after/$n/$f"; then same=$((same + 1)); else echo "differs: $n/$f"; diff=$((diff + 1)); fi
  done
done
echo "identical: $same, different: $diff"
[ $diff -eq 0 ]
