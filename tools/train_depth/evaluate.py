"""Measures the exported ONNX depth model on held-out stereo frames.

    python3 tools/train_depth/evaluate.py --onnx models/depth/densa_stereo_depth.onnx

- KITTI 00 frames 80-99 (never trained on). KITTI odometry has no depth ground truth: the
  reference is **SGBM stereo, not LiDAR** (OpenCV StereoSGBM on the full-resolution pair,
  left-right consistency check within 1 px, valid pixels only, depth = fx * B / d).
- Middlebury 2014 Motorcycle (quarter size): true disparity, depth = f * B / (d + doffs).

The model runs through ONNX Runtime on the frame resized to the network size (as densa does)
and its output is resized back to the frame (bilinear). Metrics on valid reference pixels with
depth in [0.5, 80] m: abs-rel, RMSE (m), delta < 1.25; raw (the model's metres) and
median-scaled (prediction times median(ref) / median(pred), per image). Per-image metrics are
averaged over the images. `constant` is a constant depth map, median-scaled: the floor any
useful model must beat.

`--fixture DIR` also writes the SGBM reference of KITTI 00 frame 90 sampled every 8 pixels
(`kitti00_000090_sgbm_depth.bin`, f32 LE, 0 = invalid) for `tests/depth_net.rs`.
"""

import argparse
import json
import os

import cv2
import numpy as np
import onnxruntime as ort

from data import DATA, HELD_OUT_00, KITTI00, kitti_frame_paths, middlebury, read_calib, read_rgb, resize_u8, normalise
from model import DEPTH_MAX, DEPTH_MIN, INPUT_H, INPUT_W

FIXTURE_FRAME = 90
FIXTURE_STRIDE = 8


def sgbm_depth(left_rgb, right_rgb, fx, baseline, num_disp=128):
    """Depth (m) of the left view from SGBM with a left-right check; NaN where invalid."""
    gl = cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right_rgb, cv2.COLOR_RGB2GRAY)
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disp, blockSize=block,
        P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    dl = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    # right-view disparity: match the mirrored pair
    dr = sgbm.compute(gr[:, ::-1].copy(), gl[:, ::-1].copy()).astype(np.float32)[:, ::-1] / 16.0
    h, w = dl.shape
    xs = np.arange(w)[None, :].repeat(h, 0)
    xr = np.clip(np.round(xs - dl).astype(int), 0, w - 1)
    dr_at = np.take_along_axis(dr, xr, axis=1)
    ok = (dl > 0.5) & (dr_at > 0.5) & (np.abs(dl - dr_at) <= 1.0) & (xs - dl >= 0)
    return np.where(ok, fx * baseline / np.maximum(dl, 1e-6), np.nan)


def metrics(pred, ref):
    m = np.isfinite(ref) & (ref >= DEPTH_MIN) & (ref <= DEPTH_MAX) & np.isfinite(pred) & (pred > 0)
    p, g = pred[m].astype(np.float64), ref[m].astype(np.float64)

    def of(p):
        ratio = np.maximum(p / g, g / p)
        return {
            "abs_rel": float(np.mean(np.abs(p - g) / g)),
            "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
            "d1": float(np.mean(ratio < 1.25)),
        }

    scale = np.median(g) / np.median(p)
    return {
        "raw": of(p),
        "median_scaled": of(p * scale),
        "constant": of(np.full_like(g, np.median(g))),
        "scale": float(scale),
        "valid": int(m.sum()),
    }


class OnnxDepth:
    def __init__(self, path):
        self.sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        self.name = self.sess.get_inputs()[0].name

    def __call__(self, rgb):
        x = normalise(resize_u8(rgb)).numpy()[None]
        out = self.sess.run(None, {self.name: x})[0].reshape(INPUT_H, INPUT_W)
        h, w = rgb.shape[:2]
        return cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)


def mean_of(results):
    keys = ("raw", "median_scaled", "constant")
    return {k: {m: float(np.mean([r[k][m] for r in results])) for m in ("abs_rel", "rmse", "d1")} for k in keys} | {
        "scale": float(np.median([r["scale"] for r in results])),
        "valid": int(np.mean([r["valid"] for r in results])),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--onnx", required=True)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--fixture", help="write the frame-90 SGBM reference into this folder")
    args = ap.parse_args()
    model = OnnxDepth(args.onnx)

    root = os.path.join(DATA, KITTI00)
    fx, baseline = read_calib(root)
    per_frame = []
    for i in HELD_OUT_00:
        lp, rp = kitti_frame_paths(root, i)
        left, right = read_rgb(lp), read_rgb(rp)
        ref = sgbm_depth(left, right, fx, baseline)
        per_frame.append(metrics(model(left), ref))
        if args.fixture and i == FIXTURE_FRAME:
            os.makedirs(args.fixture, exist_ok=True)
            s = FIXTURE_STRIDE
            sub = ref[s // 2 :: s, s // 2 :: s]
            sub = np.where(np.isfinite(sub) & (sub >= DEPTH_MIN) & (sub <= DEPTH_MAX), sub, 0).astype("<f4")
            sub.tofile(os.path.join(args.fixture, f"kitti00_{i:06d}_sgbm_depth.bin"))
            print(f"fixture: {sub.shape[1]}x{sub.shape[0]} samples (stride {s}, offset {s // 2}), "
                  f"{int((sub > 0).sum())} valid; frame {i}: {per_frame[-1]}")
    kitti = mean_of(per_frame)

    left, right, depth = middlebury()
    mb = metrics(model(left), depth)
    results = {"kitti00_80_99_vs_sgbm": kitti, "middlebury_motorcycle_vs_true": mb}

    def row(name, r):
        for k in ("raw", "median_scaled", "constant"):
            v = r[k]
            print(f"| {name} | {k} | {v['abs_rel']:.3f} | {v['d1']:.3f} | {v['rmse']:.2f} |")

    print("| set | scaling | abs-rel | δ<1.25 | RMSE (m) |")
    print("|---|---|---|---|---|")
    row("KITTI 00 80-99 vs SGBM", kitti)
    row("Middlebury Motorcycle vs true", mb)
    print(f"median scale ref/pred: KITTI {kitti['scale']:.3f}, Middlebury {mb['scale']:.3f}; "
          f"valid pixels per image: KITTI {kitti['valid']}, Middlebury {mb['valid']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
