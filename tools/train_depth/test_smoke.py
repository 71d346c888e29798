"""Smoke test of the training tool: a few steps on random tensors, export, ONNX Runtime check.

    python3 -m pytest tools/train_depth/test_smoke.py      # or: python3 tools/train_depth/test_smoke.py

Skips where torch (or onnx / onnxruntime) is not installed. Not part of CI's test command.
"""

import os
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

try:
    import numpy as np
    import onnxruntime as ort
    import torch

    HAVE_TORCH = True
except ImportError:  # pragma: no cover
    HAVE_TORCH = False


@unittest.skipUnless(HAVE_TORCH, "torch, numpy and onnxruntime are needed")
class SmokeTest(unittest.TestCase):
    def test_train_export_run(self):
        from losses import total_loss, warp_from_source
        from model import DEPTH_MAX, DEPTH_MIN, INPUT_H, INPUT_W, DepthNet, MetricDepth

        torch.manual_seed(0)
        torch.set_num_threads(2)
        net = DepthNet()
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        b = 2
        target = torch.rand(b, 3, INPUT_H, INPUT_W)
        # the source is the target shifted right by 4 px: true disparity 4 / W everywhere
        source = torch.roll(target, shifts=-4, dims=3)
        losses = []
        for _ in range(3):
            disps = net((target - 0.45) / 0.225)
            self.assertEqual([tuple(d.shape) for d in disps],
                             [(b, 1, INPUT_H >> s, INPUT_W >> s) for s in range(4)])
            loss, _ = total_loss(disps, target, source)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        self.assertTrue(all(np.isfinite(losses)), losses)
        # the warp with the true disparity reconstructs the target (away from the border)
        d = torch.full((b, 1, INPUT_H, INPUT_W), 4.0 / INPUT_W)
        rec, inside = warp_from_source(source, d)
        self.assertEqual(float(inside[..., :4].sum()), 0.0)
        self.assertEqual(float(inside[..., 5:].min()), 1.0)
        self.assertLess(float((rec - target)[..., 8:-8].abs().max()), 1e-4)

        net.eval()
        model = MetricDepth(net).eval()
        x = torch.randn(1, 3, INPUT_H, INPUT_W)
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "depth.onnx")
            torch.onnx.export(model, (x,), path, input_names=["image"], output_names=["depth"],
                              opset_version=17, dynamo=False)
            sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
            got = sess.run(None, {"image": x.numpy()})[0]
        with torch.no_grad():
            want = model(x).numpy()
        self.assertEqual(got.shape, (1, 1, INPUT_H, INPUT_W))
        self.assertTrue(np.all(np.isfinite(got)))
        self.assertTrue(np.all((got >= DEPTH_MIN - 1e-4) & (got <= DEPTH_MAX + 1e-3)))
        self.assertLess(float(np.max(np.abs(got - want) / want)), 1e-4)


if __name__ == "__main__":
    unittest.main()
