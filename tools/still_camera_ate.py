"""The ATE of a camera that never moves, on a TUM RGB-D sequence: the floor a SLAM result
must beat to say anything.

The frames are densa's (`--format tum`): each rgb frame with a depth map within 0.02 s (rgb
frames without one are dropped), every `--stride`-th of them, at most `--max-frames`. Each is
matched to the ground-truth pose nearest in time within `--max-diff` seconds (evo's default
0.01 s). A constant estimate has all its positions at one point, so neither SE3 nor Sim3
alignment can rotate or scale it into anything better than that point at the centroid of the
ground-truth positions: the score is their RMS distance from it, for both alignments.

Usage: python3 tools/still_camera_ate.py DIR [--stride N] [--max-frames N] [--max-diff S]
(needs numpy)
"""
import argparse

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("dir", help="a TUM RGB-D sequence folder (rgb.txt, depth.txt, groundtruth.txt)")
ap.add_argument("--stride", type=int, default=1)
ap.add_argument("--max-frames", type=int, default=None)
ap.add_argument("--max-diff", type=float, default=0.01)
args = ap.parse_args()
D = args.dir.rstrip("/") + "/"


def stamps(name, cols=1):
    rows = [l.split() for l in open(D + name) if l.strip() and not l.startswith("#")]
    return np.array([[float(x) for x in r[:cols]] for r in rows])


rgb = stamps("rgb.txt")[:, 0]
depth = stamps("depth.txt")[:, 0]
gt = stamps("groundtruth.txt", cols=4)
frames = [t for t in rgb if np.min(np.abs(depth - t)) < 0.02][:: args.stride]
if args.max_frames is not None:
    frames = frames[: args.max_frames]
positions = []
for t in frames:
    i = int(np.argmin(np.abs(gt[:, 0] - t)))
    if abs(gt[i, 0] - t) <= args.max_diff:
        positions.append(gt[i, 1:4])
p = np.array(positions)
ate = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
print(f"{len(frames)} frames, {len(p)} matched: still-camera ATE {1e3 * ate:.1f} mm")
