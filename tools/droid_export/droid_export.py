#!/usr/bin/env python3
"""Export DROID-SLAM's fnet, cnet and update operator to ONNX for densa.

    # the committed tiny test models (random init, seed 0) with reference data:
    python3 tools/droid_export/droid_export.py --widths tiny --out tests/fixtures/net --reference
    # the real architecture, random init (benchmarks):
    python3 tools/droid_export/droid_export.py --widths droid --out /tmp/droid_random
    # the real architecture from the official checkpoint:
    python3 tools/droid_export/droid_export.py --widths droid --checkpoint droid.pth --out models/droid

Writes ``droid_fnet.onnx``, ``droid_cnet.onnx``, ``droid_update.onnx`` and ``manifest.toml``
(densa's model manifest with sha256 digests) to ``--out``; batch/edges and the image size are
dynamic. Every export is checked: ONNX Runtime's outputs on a sample input must match
PyTorch's within ``--tolerance`` (max abs), else the tool exits with status 1.

``--reference`` also writes the sample inputs and PyTorch's outputs for densa's tests
(``reference.json`` + one raw little-endian ``.bin`` per tensor; see ``write_tensor``):
- ``fnet.image_u8`` / ``cnet.image_u8``: [B, H, W, 3] u8 RGB images (densa normalises them);
- ``fnet.fmap``, ``cnet.net``, ``cnet.inp``: PyTorch's outputs on them;
- ``update.{net,inp,corr,flow,ii}`` and ``update.{net_out,delta,weight,eta,upmask}``.
"""

import argparse
import hashlib
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from droid_net import (  # noqa: E402
    UPMASK_CHANNELS,
    CnetExport,
    DroidNet,
    FnetExport,
    UpdateExport,
    Widths,
    load_checkpoint,
)

# DROID-SLAM normalises RGB/255 with ImageNet statistics (motion_filter.py, droid.py).
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
U8_SCALE = 1.0 / 255.0
# DROID clamps the motion features to +-64 grid pixels (factor_graph.py).
FLOW_CLAMP_PX = 64.0
LICENCE_RANDOM = "BSD-3-Clause (DROID-SLAM architecture); weights: random initialisation"
LICENCE_CHECKPOINT = "BSD-3-Clause (DROID-SLAM code and released weights, princeton-vl)"


def normalise(images_u8):
    """[B, H, W, 3] u8 -> [B, 3, H, W] f32, (x/255 - mean) / std."""
    x = torch.from_numpy(images_u8).permute(0, 3, 1, 2).to(torch.float32) * U8_SCALE
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def sample_images(rng, batch, height, width):
    """Smooth random colour images (blurred noise, so the encoders see structure)."""
    noise = rng.random((batch, height // 4 + 2, width // 4 + 2, 3)).astype(np.float32)
    up = torch.nn.functional.interpolate(
        torch.from_numpy(noise).permute(0, 3, 1, 2), size=(height, width), mode="bilinear",
        align_corners=False,
    )
    img = up.permute(0, 2, 3, 1).numpy()
    img = img + 0.15 * rng.standard_normal(img.shape).astype(np.float32)
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def write_tensor(out_dir, index, name, array):
    """Raw little-endian values in C order; dtype and shape go to reference.json."""
    dtype = {np.dtype("float32"): "f32", np.dtype("int64"): "i64", np.dtype("uint8"): "u8"}[
        array.dtype
    ]
    file = f"{name}.bin"
    np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<")).tofile(
        os.path.join(out_dir, file)
    )
    index[name] = {"file": file, "dtype": dtype, "shape": list(array.shape)}


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def toml_shape(dims):
    return "[" + ", ".join(str(d) if isinstance(d, int) else f'"{d}"' for d in dims) + "]"


def manifest_entry(name, file, digest, licence, notes, opset, inputs, outputs, normalise_image,
                   meta):
    lines = [
        "[[model]]",
        f'name = "{name}"',
        f'file = "{file}"',
        f'licence = "{licence}"',
        f'sha256 = "{digest}"',
        f"opset = {opset}",
        f'notes = "{notes}"',
    ]
    if normalise_image:
        lines += [
            "",
            "[model.normalization]",
            f"scale = {U8_SCALE!r}",
            f"mean = {IMAGENET_MEAN}",
            f"std = {IMAGENET_STD}",
        ]
    for side, specs in (("inputs", inputs), ("outputs", outputs)):
        for tname, dtype, dims in specs:
            lines += ["", f"[[model.{side}]]", f'name = "{tname}"', f'dtype = "{dtype}"',
                      f"shape = {toml_shape(dims)}"]
    lines += ["", "[model.meta]"] + [f"{k} = {json.dumps(v)}" for k, v in meta.items()]
    return "\n".join(lines) + "\n"


def export(module, args, path, input_names, output_names, dynamic_axes, opset):
    torch.onnx.export(
        module, args, path, input_names=input_names, output_names=output_names,
        dynamic_axes=dynamic_axes, opset_version=opset, dynamo=False, do_constant_folding=True,
    )


def check_ort(path, feeds, expected, tolerance):
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    got = sess.run(None, feeds)
    worst = 0.0
    for g, e in zip(got, expected):
        worst = max(worst, float(np.max(np.abs(g - e))) if e.size else 0.0)
    print(f"  {os.path.basename(path)}: ONNX Runtime vs PyTorch max abs diff {worst:.3g}")
    if not worst <= tolerance:
        raise SystemExit(f"{path}: ONNX Runtime differs from PyTorch by {worst} > {tolerance}")
    return worst


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--widths", choices=["droid", "tiny"], default="droid",
                   help="channel widths: droid (the real architecture) or tiny (test models)")
    p.add_argument("--checkpoint", help="official DROID-SLAM state dict (droid.pth)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initialisation")
    p.add_argument("--height", type=int, default=48, help="sample image height (multiple of 8)")
    p.add_argument("--width", type=int, default=64, help="sample image width (multiple of 8)")
    p.add_argument("--batch", type=int, default=2, help="sample images for fnet/cnet")
    p.add_argument("--edges", type=int, default=3, help="sample edges for the update (>= 2)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--tolerance", type=float, default=1e-4)
    p.add_argument("--reference", action="store_true", help="write reference inputs/outputs")
    a = p.parse_args()
    if a.height % 8 or a.width % 8 or a.edges < 2:
        raise SystemExit("--height/--width must be multiples of 8 and --edges at least 2")
    if a.checkpoint and a.widths != "droid":
        raise SystemExit("--checkpoint needs --widths droid")

    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    widths = Widths.droid() if a.widths == "droid" else Widths.tiny()
    model = DroidNet(widths)
    if a.checkpoint:
        load_checkpoint(model, a.checkpoint)
    model.eval()
    os.makedirs(a.out, exist_ok=True)
    origin = (f"checkpoint {os.path.basename(a.checkpoint)}" if a.checkpoint
              else f"random init, seed {a.seed}")
    licence = LICENCE_CHECKPOINT if a.checkpoint else LICENCE_RANDOM
    notes = (f"tools/droid_export/droid_export.py --widths {a.widths}; {origin}; "
             f"torch {torch.__version__.split('+')[0]}")

    h8, w8 = a.height // 8, a.width // 8
    images_u8 = sample_images(rng, a.batch, a.height, a.width)
    image = normalise(images_u8)
    e = a.edges
    net0 = torch.tanh(torch.from_numpy(rng.standard_normal((e, widths.hidden_dim, h8, w8))
                                       .astype(np.float32)))
    inp0 = torch.relu(torch.from_numpy(rng.standard_normal((e, widths.context_dim, h8, w8))
                                       .astype(np.float32)))
    corr0 = torch.from_numpy(rng.standard_normal((e, widths.corr_planes, h8, w8))
                             .astype(np.float32))
    flow0 = torch.from_numpy((2.0 * rng.standard_normal((e, 4, h8, w8))).astype(np.float32))
    flow0 = flow0.clamp(-FLOW_CLAMP_PX, FLOW_CLAMP_PX)
    # Edges 0 .. e-2 leave frame 0 (pooled together), the last one leaves frame 1.
    ii0 = torch.tensor([0] * (e - 1) + [1], dtype=torch.int64)

    fnet, cnet, update = FnetExport(model), CnetExport(model), UpdateExport(model)
    with torch.no_grad():
        fmap = fnet(image)
        net, inp = cnet(image)
        upd = update(net0, inp0, corr0, flow0, ii0)

    img_axes = {0: "batch", 2: "height", 3: "width"}
    grid_axes = {0: "batch", 2: "h8", 3: "w8"}
    edge_axes = {0: "edges", 2: "h8", 3: "w8"}
    files = {}
    paths = {k: os.path.join(a.out, f"droid_{k}.onnx") for k in ("fnet", "cnet", "update")}
    export(fnet, (image,), paths["fnet"], ["image"], ["fmap"],
           {"image": img_axes, "fmap": grid_axes}, a.opset)
    export(cnet, (image,), paths["cnet"], ["image"], ["net", "inp"],
           {"image": img_axes, "net": grid_axes, "inp": grid_axes}, a.opset)
    export(update, (net0, inp0, corr0, flow0, ii0), paths["update"],
           ["net", "inp", "corr", "flow", "ii"], ["net_out", "delta", "weight", "eta", "upmask"],
           {"net": edge_axes, "inp": edge_axes, "corr": edge_axes, "flow": edge_axes,
            "ii": {0: "edges"}, "net_out": edge_axes,
            "delta": {0: "edges", 1: "h8", 2: "w8"}, "weight": {0: "edges", 1: "h8", 2: "w8"},
            "eta": {0: "edges", 1: "h8", 2: "w8"}, "upmask": edge_axes}, a.opset)

    print(f"exported {a.widths} widths ({origin}) to {a.out}")
    np_img = image.numpy()
    check_ort(paths["fnet"], {"image": np_img}, [fmap.numpy()], a.tolerance)
    check_ort(paths["cnet"], {"image": np_img}, [net.numpy(), inp.numpy()], a.tolerance)
    upd_feeds = {"net": net0.numpy(), "inp": inp0.numpy(), "corr": corr0.numpy(),
                 "flow": flow0.numpy(), "ii": ii0.numpy()}
    check_ort(paths["update"], upd_feeds, [t.numpy() for t in upd], a.tolerance)

    meta = {"stride": 8, "feature_dim": widths.fnet_dim, "hidden_dim": widths.hidden_dim,
            "context_dim": widths.context_dim, "corr_levels": widths.levels,
            "corr_radius": widths.radius, "widths": a.widths}
    W = widths
    entries = [
        manifest_entry("droid_fnet", "droid_fnet.onnx", sha256(paths["fnet"]), licence,
                       "DROID-SLAM feature encoder (instance norm). " + notes, a.opset,
                       [("image", "f32", ["batch", 3, "height", "width"])],
                       [("fmap", "f32", ["batch", W.fnet_dim, "h8", "w8"])], True, meta),
        manifest_entry("droid_cnet", "droid_cnet.onnx", sha256(paths["cnet"]), licence,
                       "DROID-SLAM context encoder: net = tanh, inp = relu. " + notes, a.opset,
                       [("image", "f32", ["batch", 3, "height", "width"])],
                       [("net", "f32", ["batch", W.hidden_dim, "h8", "w8"]),
                        ("inp", "f32", ["batch", W.context_dim, "h8", "w8"])], True, meta),
        manifest_entry("droid_update", "droid_update.onnx", sha256(paths["update"]), licence,
                       "DROID-SLAM ConvGRU update with GraphAgg pooling over edges sharing ii. "
                       + notes, a.opset,
                       [("net", "f32", ["edges", W.hidden_dim, "h8", "w8"]),
                        ("inp", "f32", ["edges", W.context_dim, "h8", "w8"]),
                        ("corr", "f32", ["edges", W.corr_planes, "h8", "w8"]),
                        ("flow", "f32", ["edges", 4, "h8", "w8"]),
                        ("ii", "i64", ["edges"])],
                       [("net_out", "f32", ["edges", W.hidden_dim, "h8", "w8"]),
                        ("delta", "f32", ["edges", "h8", "w8", 2]),
                        ("weight", "f32", ["edges", "h8", "w8", 2]),
                        ("eta", "f32", ["edges", "h8", "w8"]),
                        ("upmask", "f32", ["edges", UPMASK_CHANNELS, "h8", "w8"])], False, meta),
    ]
    header = ("# densa model manifest (see src/net/manifest.rs), written by\n"
              "# tools/droid_export/droid_export.py.\n\n")
    with open(os.path.join(a.out, "manifest.toml"), "w") as f:
        f.write(header + "\n".join(entries))

    if a.reference:
        index = {}
        write_tensor(a.out, index, "fnet.image_u8", images_u8)
        write_tensor(a.out, index, "fnet.fmap", fmap.numpy())
        write_tensor(a.out, index, "cnet.net", net.numpy())
        write_tensor(a.out, index, "cnet.inp", inp.numpy())
        for k, v in upd_feeds.items():
            write_tensor(a.out, index, f"update.{k}", v)
        for k, v in zip(["net_out", "delta", "weight", "eta", "upmask"], upd):
            write_tensor(a.out, index, f"update.{k}", v.numpy())
        with open(os.path.join(a.out, "reference.json"), "w") as f:
            json.dump({"format": "raw little-endian, C order; dtype f32 | i64 | u8",
                       "generator": notes, "tensors": index}, f, indent=1, sort_keys=True)
            f.write("\n")
        print(f"  wrote {len(index)} reference tensors")


if __name__ == "__main__":
    main()
