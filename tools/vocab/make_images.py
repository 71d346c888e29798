#!/usr/bin/env python3
"""Generic training images for densa's default vocabulary (models/README.md).

Writes OUT/generated/*.png: procedural scenes (polygons, ellipses, lines, text in several
fonts, checker and stripe patches, gradients, noise; blurred, warped and lit at random) and
OUT/middlebury/*.png: crops and rescales of the Middlebury 2014 motorcycle pair. Deterministic
for a seed. Needs numpy and opencv (opencv-python-headless).

    python3 tools/vocab/make_images.py --out /tmp/vocab_images [--n 300] [--seed 0]
"""
import argparse
import os

import cv2
import numpy as np

FONTS = [
    cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
]
WORDS = "desk monitor keyboard office street car tree window door lamp book shelf chair" \
        " SLAM 0123456789 ABCDEFGHIJ klmnopqrst".split()


def colour(rng):
    return tuple(int(c) for c in rng.integers(0, 256, 3))


def scene(rng, w=640, h=480):
    img = np.zeros((h, w, 3), np.float32)
    # Background: a gradient plus smooth noise.
    g0, g1 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    t = np.linspace(0, 1, w)[None, :, None] if rng.random() < 0.5 else np.linspace(0, 1, h)[:, None, None]
    img[:] = g0 * (1 - t) + g1 * t
    small = rng.uniform(-60, 60, (h // 32 + 1, w // 32 + 1, 3)).astype(np.float32)
    img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(rng.integers(15, 60)):
        kind = rng.integers(0, 7)
        c = colour(rng)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if kind == 0:
            pts = rng.integers(-80, 80, (rng.integers(3, 7), 2)) + [x, y]
            cv2.fillPoly(img, [pts.astype(np.int32)], c)
        elif kind == 1:
            cv2.ellipse(img, (x, y), (int(rng.integers(3, 70)), int(rng.integers(3, 70))),
                        float(rng.uniform(0, 180)), 0, 360, c, -1 if rng.random() < 0.7 else 2)
        elif kind == 2:
            x2, y2 = int(rng.integers(0, w)), int(rng.integers(0, h))
            cv2.line(img, (x, y), (x2, y2), c, int(rng.integers(1, 6)))
        elif kind == 3:
            text = " ".join(rng.choice(WORDS, rng.integers(1, 4)))
            cv2.putText(img, text, (x, y), FONTS[rng.integers(0, len(FONTS))],
                        float(rng.uniform(0.5, 2.5)), c, int(rng.integers(1, 4)))
        elif kind == 4:
            s = int(rng.integers(4, 20))
            n = int(rng.integers(2, 8))
            c2 = colour(rng)
            for i in range(n):
                for j in range(n):
                    cv2.rectangle(img, (x + i * s, y + j * s), (x + (i + 1) * s, y + (j + 1) * s),
                                  c if (i + j) % 2 else c2, -1)
        elif kind == 5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 150)), y + int(rng.integers(10, 150))),
                          c, -1 if rng.random() < 0.6 else int(rng.integers(1, 5)))
        else:
            s = int(rng.integers(3, 12))
            for i in range(int(rng.integers(3, 12))):
                cv2.line(img, (x + i * s, y), (x + i * s + int(rng.integers(-30, 30)), y + 80), c, 2)
    # Random perspective warp, blur, light and sensor noise.
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = (src + rng.uniform(-0.12, 0.12, (4, 2)) * [w, h]).astype(np.float32)
    img = cv2.warpPerspective(img, cv2.getPerspectiveTransform(src, dst), (w, h),
                              borderMode=cv2.BORDER_REFLECT)
    if rng.random() < 0.6:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 2.0)))
    img = img.astype(np.float32) * rng.uniform(0.6, 1.3) + rng.normal(0, rng.uniform(1, 6), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--middlebury", default=os.path.join(
        os.environ.get("DENSA_DATA", "../shared/data"), "middlebury2014_motorcycle_quarter"))
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    gen = os.path.join(a.out, "generated")
    os.makedirs(gen, exist_ok=True)
    for i in range(a.n):
        cv2.imwrite(os.path.join(gen, f"{i:04d}.png"), scene(rng))
    mid = os.path.join(a.out, "middlebury")
    os.makedirs(mid, exist_ok=True)
    k = 0
    for side in ("left", "right"):
        path = os.path.join(a.middlebury, f"motorcycle_{side}.png")
        img = cv2.imread(path)
        if img is None:
            print(f"skipping {path}: not readable")
            continue
        h, w = img.shape[:2]
        for _ in range(15):
            s = rng.uniform(0.6, 1.0)
            cw, ch = int(w * s), int(h * s)
            x, y = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
            crop = cv2.resize(img[y:y + ch, x:x + cw], (640, int(640 * ch / cw)))
            cv2.imwrite(os.path.join(mid, f"{k:04d}.png"), crop)
            k += 1
    print(f"{a.n} generated and {k} Middlebury images under {a.out}")


if __name__ == "__main__":
    main()
