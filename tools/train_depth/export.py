"""Exports the trained network to ONNX with densa's depth-model contract and writes the
manifest next to it.

    python3 tools/train_depth/export.py --weights /tmp/depth_train/depth_net.pt \
        --out models/depth/densa_stereo_depth.onnx

Input `image [1, 3, 128, 416]` f32, `(u8 / 255 - 0.45) / 0.225` per channel; output
`depth [1, 1, 128, 416]` f32, metric depth in metres: the predicted disparity (a fraction of
the width) is turned into depth inside the graph with KITTI's (fx / width) * baseline and
clamped to [0.5, 80] m. Checks ONNX Runtime against PyTorch (max relative difference <= 1e-4).
"""

import argparse
import hashlib
import os

import numpy as np
import torch

from model import DEPTH_MAX, DEPTH_MIN, INPUT_H, INPUT_W, KITTI_BASELINE, KITTI_FX, KITTI_WIDTH, NORM_MEAN, NORM_STD, RIG, DepthNet, MetricDepth, count_parameters

NAME = "densa_stereo_depth"

MANIFEST = """# The depth network trained in this repository (tools/train_depth/, see models/README.md,
# "Depth network trained here"). Written by tools/train_depth/export.py.

[[model]]
name = "{name}"
file = "{file}"
licence = "{licence}"
sha256 = "{sha}"
opset = 17
notes = "{notes}"

[model.normalization]
scale = 0.00392156862745098
mean = [{mean}, {mean}, {mean}]
std = [{std}, {std}, {std}]

[[model.inputs]]
name = "image"
dtype = "f32"
shape = [1, 3, {h}, {w}]

[[model.outputs]]
name = "depth"
dtype = "f32"
shape = [1, 1, {h}, {w}]

[model.meta]
output = "metric_depth"
input_height = {h}
input_width = {w}
parameters = {params}
depth_min_m = {dmin}
depth_max_m = {dmax}
rig_fx_px = {fx}
rig_width_px = {rw}
rig_baseline_m = {b:.5f}
"""

LICENCE = "weights trained on KITTI odometry (CC BY-NC-SA 3.0): non-commercial use"
NOTES = (
    "Small U-Net (grey input: the three channels are averaged) trained here, self-supervised from "
    "KITTI stereo pairs (MonoDepth2-style). Metric depth in metres, clamped to [{dmin}, {dmax}]: "
    "depth = (fx/width)*baseline / disparity with KITTI's rig ({fx}/{rw} px, {b:.4f} m), so the scale "
    "holds for cameras with KITTI's focal-per-width; on other cameras depth is off by their "
    "focal-per-width ratio to KITTI's (the prior's scale recovery handles relative use). Weak: "
    "131 training pairs."
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.manual_seed(0)
    net = DepthNet()
    net.load_state_dict(torch.load(args.weights, map_location="cpu"))
    net.eval()
    model = MetricDepth(net).eval()
    x = torch.randn(1, 3, INPUT_H, INPUT_W)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    torch.onnx.export(model, (x,), args.out, input_names=["image"], output_names=["depth"],
                      opset_version=17, dynamo=False)
    import onnxruntime as ort

    sess = ort.InferenceSession(args.out, providers=["CPUExecutionProvider"])
    got = sess.run(None, {"image": x.numpy()})[0]
    with torch.no_grad():
        want = model(x).numpy()
    assert got.shape == (1, 1, INPUT_H, INPUT_W), got.shape
    rel = float(np.max(np.abs(got - want) / want))
    print(f"onnxruntime vs torch: max relative difference {rel:.2e}")
    if rel > 1e-4:
        raise SystemExit(f"onnxruntime differs from torch: {rel}")
    sha = hashlib.sha256(open(args.out, "rb").read()).hexdigest()
    fmt = dict(dmin=DEPTH_MIN, dmax=DEPTH_MAX, fx=KITTI_FX, rw=KITTI_WIDTH, b=KITTI_BASELINE)
    text = MANIFEST.format(
        name=NAME, file=os.path.basename(args.out), licence=LICENCE, sha=sha,
        notes=NOTES.format(**fmt), mean=NORM_MEAN, std=NORM_STD, h=INPUT_H, w=INPUT_W,
        params=count_parameters(net), **fmt,
    )
    with open(os.path.join(os.path.dirname(os.path.abspath(args.out)), "manifest.toml"), "w") as f:
        f.write(text)
    print(f"{args.out}: {os.path.getsize(args.out)} bytes, sha256 {sha}, "
          f"{count_parameters(net)} parameters, rig {RIG:.5f} m")


if __name__ == "__main__":
    main()
