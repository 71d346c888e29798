"""Rectified stereo pairs for training and evaluation.

Training set: KITTI odometry 00 frames 0-79 (`kitti_odometry_00_first100`) and the 51 frames of
`kitti_odometry_snippet/KITTI_sequence_2` (same calibration as 00-02). Held out: KITTI 00
frames 80-99 and the Middlebury pair (never trained on).

Every pair gives two samples: (left, right) and (flip(right), flip(left)): a horizontally
flipped right image is a "left" image whose right partner is the flipped left image, so one
warp direction (sample the source at x - d) trains both views (MonoDepth's flip-and-swap).
"""

import os

import cv2
import numpy as np
import torch

from model import INPUT_H, INPUT_W, NORM_MEAN, NORM_STD

DATA = os.environ.get("DENSA_DATA", os.path.join(os.path.dirname(__file__), "../../../shared/data"))
KITTI00 = "kitti_odometry_00_first100"
SNIPPET = "kitti_odometry_snippet/KITTI_sequence_2"
MIDDLEBURY = "middlebury2014_motorcycle_quarter"

TRAIN_00 = range(0, 80)
HELD_OUT_00 = range(80, 100)


def read_calib(folder):
    """(fx, baseline) from a KITTI calib.txt with P0 and P1 (24 numbers, labels optional)."""
    text = open(os.path.join(folder, "calib.txt")).read().replace("P0:", " ").replace("P1:", " ")
    v = [float(t) for t in text.split()]
    p0, p1 = v[:12], v[12:24]
    fx = p0[0]
    return fx, -p1[3] / p1[0]


def kitti_frame_paths(folder, index):
    for ext in (".png", ".jpg"):
        left = os.path.join(folder, "image_l", f"{index:06d}{ext}")
        if os.path.exists(left):
            return left, os.path.join(folder, "image_r", f"{index:06d}{ext}")
    raise FileNotFoundError(f"{folder}: frame {index}")


def read_rgb(path):
    """uint8 RGB `[H, W, 3]` (grey files become three equal channels, as densa loads them)."""
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_u8(rgb, w=INPUT_W, h=INPUT_H):
    """Bilinear resize (densa resizes with a triangle filter; for downsizing by ~3x cv2's
    INTER_AREA is closer to it than INTER_LINEAR)."""
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)


def normalise(rgb_u8):
    """`[H, W, 3]` uint8 -> `[3, H, W]` float, `(u8 / 255 - mean) / std`."""
    x = torch.from_numpy(rgb_u8.astype(np.float32) / 255.0).permute(2, 0, 1)
    return (x - NORM_MEAN) / NORM_STD


def training_pairs():
    """List of (name, left_u8, right_u8) at the network size."""
    pairs = []
    for folder, indices in ((KITTI00, TRAIN_00), (SNIPPET, range(0, 51))):
        root = os.path.join(DATA, folder)
        for i in indices:
            lp, rp = kitti_frame_paths(root, i)
            pairs.append((f"{folder}/{i:06d}", resize_u8(read_rgb(lp)), resize_u8(read_rgb(rp))))
    return pairs


class StereoSamples(torch.utils.data.Dataset):
    """(target, source) tensors `[3, H, W]` in [0, 1] (photometric loss space) with colour
    jitter; index 2k is pair k as it is, 2k + 1 the flipped and swapped pair."""

    def __init__(self, pairs, augment=True, seed=0):
        self.pairs = pairs
        self.augment = augment
        self.rng = np.random.default_rng(seed)

    def __len__(self):
        return 2 * len(self.pairs)

    def __getitem__(self, idx):
        _, left, right = self.pairs[idx // 2]
        if idx % 2 == 0:
            target, source = left, right
        else:
            target, source = right[:, ::-1], left[:, ::-1]
        t = torch.from_numpy(np.ascontiguousarray(target).astype(np.float32) / 255.0).permute(2, 0, 1)
        s = torch.from_numpy(np.ascontiguousarray(source).astype(np.float32) / 255.0).permute(2, 0, 1)
        if self.augment and self.rng.random() < 0.5:
            # the same jitter on both views (MonoDepth2): brightness, contrast, gamma
            b = self.rng.uniform(0.8, 1.2)
            c = self.rng.uniform(0.8, 1.2)
            g = self.rng.uniform(0.8, 1.2)

            def jitter(x):
                m = x.mean()
                x = ((x - m) * c + m) * b
                return x.clamp(0, 1) ** g

            t_aug = jitter(t)
        else:
            t_aug = t
        # the network sees the jittered target; the loss compares the unjittered images
        return (t_aug - NORM_MEAN) / NORM_STD, t, s


def middlebury():
    """(left_u8, right_u8, depth_m with NaN where unknown) at the pair's own size (741x500)."""
    root = os.path.join(DATA, MIDDLEBURY)
    left = read_rgb(os.path.join(root, "motorcycle_left.png"))
    right = read_rgb(os.path.join(root, "motorcycle_right.png"))
    disp = np.load(os.path.join(root, "motorcycle_disp.npz"))["arr_0"].astype(np.float64)
    # calibration for this (quarter) size, from PROVENANCE.md
    f, doffs, baseline = 994.978, 31.086, 0.193001
    depth = np.where(np.isfinite(disp) & (disp > 0), f * baseline / (disp + doffs), np.nan)
    return left, right, depth
