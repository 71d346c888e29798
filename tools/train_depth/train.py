"""Trains the depth network self-supervised from rectified stereo pairs (see README.md).

    nice -n 10 python3 tools/train_depth/train.py --out /tmp/depth_train

Writes `OUT/depth_net.pt` (state dict) and `OUT/train_log.txt`. Seeds are fixed; CPU training
is still not bit-reproducible across machines or torch versions.
"""

import argparse
import math
import os
import random
import time

import numpy as np
import torch

from data import StereoSamples, training_pairs
from losses import total_loss
from model import DepthNet, count_parameters

WARMUP = 20


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=0, help="training steps (0: fill --minutes)")
    ap.add_argument("--minutes", type=float, default=30.0, help="time budget when --steps is 0")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    os.makedirs(args.out, exist_ok=True)

    pairs = training_pairs()
    samples = StereoSamples(pairs, augment=True, seed=args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    loader = torch.utils.data.DataLoader(samples, batch_size=args.batch, shuffle=True, drop_last=True, generator=gen)

    net = DepthNet()
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    log = open(os.path.join(args.out, "train_log.txt"), "w")

    def say(msg):
        print(msg, flush=True)
        log.write(msg + "\n")
        log.flush()

    # Schedule: linear warm-up over WARMUP steps, then cosine decay to 2% at the last step.
    # The number of steps is --steps, or (with --minutes) fixed after the warm-up from the
    # measured step time so that training fills the time budget; the log names it, and
    # --steps N replays the same schedule on another machine.
    total_steps = args.steps
    say(f"{len(pairs)} stereo pairs, {len(samples)} samples, {count_parameters(net)} parameters, "
        f"batch {args.batch}, lr {args.lr}, " + (f"{total_steps} steps" if total_steps else f"{args.minutes} min"))

    def lr_at(step):
        if step < WARMUP:
            return args.lr * (step + 1) / WARMUP
        frac = min(1.0, (step - WARMUP) / max(1, total_steps - WARMUP))
        return args.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))

    t0 = time.time()
    step = 0
    epoch = 0
    while total_steps == 0 or step < total_steps:
        epoch += 1
        net.train()
        acc, n = 0.0, 0
        for x, target, source in loader:
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            disps = net(x)
            loss, stats = total_loss(disps, target, source)
            opt.zero_grad()
            loss.backward()
            opt.step()
            acc += float(loss.detach())
            n += 1
            step += 1
            if total_steps == 0 and step == WARMUP:
                per_step = (time.time() - t0) / step
                total_steps = max(WARMUP + 1, int(60 * args.minutes / per_step))
                say(f"{per_step:.2f} s/step over the warm-up: {total_steps} steps in all")
            if total_steps and step >= total_steps:
                break
        d = disps[0].detach()
        say(f"epoch {epoch} step {step} lr {lr_at(step - 1):.2e} loss {acc / max(n, 1):.4f} photo {stats['photo']:.4f} "
            f"kept {stats['kept']:.2f} disp [{float(d.min()):.4f}, {float(d.median()):.4f}, {float(d.max()):.4f}] "
            f"t {time.time() - t0:.0f}s")
        torch.save(net.state_dict(), os.path.join(args.out, "depth_net.pt"))
    say(f"trained {step} steps in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
