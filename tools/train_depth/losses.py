"""Self-supervised stereo losses (MonoDepth2): SSIM + L1 photometric reconstruction with
auto-masking, and edge-aware smoothness of the mean-normalised disparity."""

import torch
import torch.nn.functional as F

SSIM_WEIGHT = 0.85
SMOOTHNESS = 1e-3


def ssim(x, y):
    """Per-pixel (1 - SSIM) / 2 with a 3x3 window (MonoDepth2's SSIM layer)."""
    c1, c2 = 0.01**2, 0.03**2
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    n = (2 * mx * my + c1) * (2 * sxy + c2)
    d = (mx * mx + my * my + c1) * (sx + sy + c2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric(pred, target):
    """`[B, 1, H, W]` per-pixel 0.85 * SSIM term + 0.15 * L1."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    s = ssim(pred, target).mean(1, keepdim=True)
    return SSIM_WEIGHT * s + (1 - SSIM_WEIGHT) * l1


def warp_from_source(source, disp):
    """Reconstructs the target ("left") view by sampling `source` ("right") at x - d, with
    `disp` a fraction of the image width, `[B, 1, H, W]` at the source's size. Also returns
    the mask of target pixels whose match lies inside the source (the band at the target's
    left edge that the source camera does not see is 0)."""
    b, _, h, w = source.shape
    ys, xs = torch.meshgrid(
        torch.linspace(-1 + 1 / h, 1 - 1 / h, h),
        torch.linspace(-1 + 1 / w, 1 - 1 / w, w),
        indexing="ij",
    )
    gx = xs.unsqueeze(0) - 2 * disp[:, 0]
    gy = ys.unsqueeze(0).expand_as(gx)
    grid = torch.stack([gx, gy], dim=-1)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return warped, (gx >= -1).unsqueeze(1).float()


def smoothness(disp, image):
    """Edge-aware first-order smoothness of `disp / mean(disp)`."""
    d = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs()
    dy = (d[:, :, :-1, :] - d[:, :, 1:, :]).abs()
    ix = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def total_loss(disps, target, source, automask=True):
    """Sum over scales of the per-pixel (auto-masked) reprojection loss at full resolution,
    over the pixels whose match is inside the source view, plus the smoothness at each
    scale's own resolution, averaged over the scales."""
    target = target.mean(1, keepdim=True)  # grey, as the network sees it
    source = source.mean(1, keepdim=True)
    h, w = target.shape[-2:]
    identity = None
    if automask:
        identity = photometric(source, target)
        identity = identity + 1e-5 * torch.randn_like(identity)
    total = 0.0
    stats = {}
    for s, disp in enumerate(disps):
        full = disp if disp.shape[-2:] == (h, w) else F.interpolate(disp, (h, w), mode="bilinear", align_corners=False)
        warped, inside = warp_from_source(source, full)
        reproj = photometric(warped, target)
        if automask:
            per_pixel, idx = torch.cat([identity, reproj], dim=1).min(dim=1)
            masked = (idx == 1).float().mean()
        else:
            per_pixel, masked = reproj[:, 0], torch.tensor(1.0)
        small = target if disp.shape[-2:] == (h, w) else F.interpolate(target, disp.shape[-2:], mode="area")
        inside = inside[:, 0]
        loss = (per_pixel * inside).sum() / inside.sum().clamp(min=1) + SMOOTHNESS / (2**s) * smoothness(disp, small)
        total = total + loss
        if s == 0:
            stats = {"photo": float(per_pixel.detach().mean()), "kept": float(masked)}
    return total / len(disps), stats
