"""The depth network: a small U-Net that predicts sigmoid disparity at four scales.

Input: `[B, 3, H, W]` normalised as `(u8 / 255 - 0.45) / 0.225` per channel (the same mean and
std for every channel). The network averages the three channels first, so it sees grey images
(KITTI's odometry images are grey; colour frames are reduced to grey the same way).

Output of `DepthNet`: a list of four disparity maps, full resolution first, then 1/2, 1/4, 1/8,
each `[B, 1, h, w]` as a *fraction of the image width* in `[DISP_MIN, DISP_MAX]`
(MonoDepth2's `min_disp + (max_disp - min_disp) * sigmoid`).

`MetricDepth` wraps it for export: depth = RIG / disparity, clamped to `[DEPTH_MIN, DEPTH_MAX]`
metres, where RIG = (fx / width) * baseline of the training rig (KITTI 00-02).
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

# KITTI odometry 00-02 (calib.txt: P0, P1): fx = 718.856 px at width 1241, baseline = 386.1448 / fx.
KITTI_FX = 718.856
KITTI_WIDTH = 1241
KITTI_BASELINE = 386.1448 / 718.856  # 0.53716 m
RIG = KITTI_FX / KITTI_WIDTH * KITTI_BASELINE  # metres × (disparity / width) = 0.31116

DEPTH_MIN = 0.5
DEPTH_MAX = 80.0
DISP_MIN = RIG / DEPTH_MAX  # fraction of width at 80 m
DISP_MAX = RIG / DEPTH_MIN  # fraction of width at 0.5 m
INIT_DEPTH = 15.0

INPUT_H = 128
INPUT_W = 416
NORM_MEAN = 0.45
NORM_STD = 0.225


def conv(cin, cout, stride=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, padding_mode="reflect"),
        nn.BatchNorm2d(cout),
        nn.ELU(inplace=True),
    )


class DepthNet(nn.Module):
    """Encoder (stride 2, 4, 8, 16, 32) and decoder with skip connections."""

    ENC = (16, 32, 64, 128, 192)
    DEC = (16, 32, 64, 128)

    def __init__(self):
        super().__init__()
        e = self.ENC
        self.enc = nn.ModuleList()
        cin = 1
        for c in e:
            self.enc.append(nn.Sequential(conv(cin, c, 2), conv(c, c)))
            cin = c
        d = self.DEC
        # decoder level k (k = 3..0) brings the map from 1/2^(k+2) to 1/2^(k+1) ... and level
        # "full" to full resolution; disparity heads at 1/8, 1/4, 1/2 and 1/1.
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        prev = e[-1]
        for k in (3, 2, 1, 0):
            self.up.append(conv(prev, d[k]))
            self.fuse.append(conv(d[k] + e[k], d[k]))
            prev = d[k]
        self.up_full = conv(d[0], d[0])
        self.fuse_full = conv(d[0], d[0])
        # heads: after decoder levels at 1/8 (k=2 -> output size of enc[2]), 1/4, 1/2, full
        self.heads = nn.ModuleList(
            [nn.Conv2d(d[k], 1, 3, padding=1, padding_mode="reflect") for k in (2, 1, 0, 0)]
        )
        # start near a typical street disparity (INIT_DEPTH metres) rather than at the middle of
        # the sigmoid's range (~1 m), where the warp samples far outside the overlap
        init = (RIG / INIT_DEPTH - DISP_MIN) / (DISP_MAX - DISP_MIN)
        for head in self.heads:
            nn.init.constant_(head.bias, math.log(init / (1 - init)))

    def forward(self, x):
        x = x.mean(dim=1, keepdim=True)
        skips = []
        for stage in self.enc:
            x = stage(x)
            skips.append(x)
        y = skips[-1]
        outs = []
        for i, k in enumerate((3, 2, 1, 0)):
            y = self.up[i](y)
            y = F.interpolate(y, size=skips[k].shape[-2:], mode="nearest")
            y = self.fuse[i](torch.cat([y, skips[k]], dim=1))
            if k <= 2:
                outs.append(self.heads[2 - k](y))  # k=2 -> head0 (1/8), k=1 -> 1/4, k=0 -> 1/2
        y = self.up_full(y)
        y = F.interpolate(y, scale_factor=2, mode="nearest")
        y = self.fuse_full(y)
        outs.append(self.heads[3](y))
        disps = [DISP_MIN + (DISP_MAX - DISP_MIN) * torch.sigmoid(o) for o in outs]
        return disps[::-1]  # full, 1/2, 1/4, 1/8


class MetricDepth(nn.Module):
    """Export wrapper: full-resolution metric depth `[1, 1, H, W]` in metres."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        disp = self.net(image)[0]
        return torch.clamp(RIG / disp, DEPTH_MIN, DEPTH_MAX)


def count_parameters(net):
    return sum(p.numel() for p in net.parameters())


if __name__ == "__main__":
    net = DepthNet()
    print("parameters:", count_parameters(net))
    outs = net(torch.zeros(2, 3, INPUT_H, INPUT_W))
    print([tuple(o.shape) for o in outs])
