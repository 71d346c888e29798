#!/usr/bin/env python3
"""Tiny depth networks with the I/O contracts densa expects of Depth Anything, MiDaS and
ZoeDepth (see models/README.md), for tests: a few random-init convolutions, exported to ONNX
with reference outputs on a fixed synthetic image.

    python3 tools/make_depth_models.py --out tests/fixtures/prior

Writes, per model NAME: NAME.onnx, NAME.input_u8.bin (the H x W x 3 RGB test image, u8),
NAME.output.bin (the network output, f32 little endian, row-major) and checks the ONNX
output against PyTorch with onnxruntime (max abs difference printed, must be <= 1e-5).
Deterministic: torch.manual_seed(SEED + index).
"""
import argparse
import pathlib

import numpy as np
import torch
import torch.nn as nn

SEED = 20240606
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]

# name, input (height, width), mean, std, output kind, output rank
MODELS = [
    # Depth Anything V2: ImageNet normalisation, relative inverse depth [1, H, W].
    ("tiny_depth_anything", (28, 42), IMAGENET_MEAN, IMAGENET_STD, "relative", 3),
    # MiDaS: ImageNet normalisation, relative inverse depth [1, H, W].
    ("tiny_midas", (32, 32), IMAGENET_MEAN, IMAGENET_STD, "relative", 3),
    # ZoeDepth: input in [0, 1] (mean 0, std 1), metric depth in metres [1, 1, H, W].
    ("tiny_zoedepth", (24, 32), [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], "metric", 4),
]


class TinyDepth(nn.Module):
    def __init__(self, kind, rank):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(3, 8, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(8, 8, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(8, 1, 3, padding=1),
        )
        self.kind = kind
        self.rank = rank

    def forward(self, image):
        x = self.body(image)
        # Positive outputs: relative inverse depth (near = large) or metres.
        x = nn.functional.softplus(x) + (0.1 if self.kind == "relative" else 0.5)
        return x[:, 0] if self.rank == 3 else x


def test_image(h, w):
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 7 + y * 13 + c * 50) % 256 for c in range(3)], axis=-1)
    return img.astype(np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tests/fixtures/prior")
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import onnxruntime as ort

    for i, (name, (h, w), mean, std, kind, rank) in enumerate(MODELS):
        torch.manual_seed(SEED + i)
        model = TinyDepth(kind, rank).eval()
        img = test_image(h, w)
        x = (img.astype(np.float32) / 255.0 - np.array(mean, np.float32)) / np.array(std, np.float32)
        x = torch.from_numpy(x.transpose(2, 0, 1)[None].copy())
        with torch.no_grad():
            ref = model(x).numpy().astype(np.float32)
        onnx_path = out / f"{name}.onnx"
        torch.onnx.export(
            model, (x,), str(onnx_path), input_names=["image"], output_names=["depth"],
            opset_version=17, dynamo=False,
        )
        sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"image": x.numpy()})[0]
        diff = float(np.abs(got - ref).max())
        assert diff <= 1e-5, (name, diff)
        (out / f"{name}.input_u8.bin").write_bytes(img.tobytes())
        (out / f"{name}.output.bin").write_bytes(ref.astype("<f4").tobytes())
        print(f"{name}: input [1, 3, {h}, {w}] -> output {list(ref.shape)}, onnx vs torch max |diff| {diff:.2e}")


if __name__ == "__main__":
    main()
