"""Converts an original Depth Anything V2 checkpoint (.pth, a plain state dict) into a folder
odgpu (and transformers) can load: model.safetensors in HuggingFace names + config.json.

    python tools/convert_pth.py depth_anything_v2_metric_vkitti_vits.pth dav2-metric-outdoor-vits

The encoder size comes from the tensor shapes. Whether the model is metric cannot be read from
the tensors: the official file names say it (metric_hypersim = indoor, max depth 20 m;
metric_vkitti = outdoor, 80 m; otherwise relative); --metric/--relative/--max-depth override.
Needs torch and safetensors; odgpu itself never runs Python.
"""
import argparse
import json
import os
import sys

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(__file__))
from dav2_reference import hf_config, hf_state_dict  # noqa: E402

PRESETS = {
    384: dict(depth=12, heads=6, taps=[2, 5, 8, 11]),
    768: dict(depth=12, heads=12, taps=[2, 5, 8, 11]),
    1024: dict(depth=24, heads=16, taps=[4, 11, 17, 23]),
}


def config_from_shapes(sd, output):
    dim = sd["pretrained.pos_embed"].shape[2]
    if dim not in PRESETS:
        raise SystemExit(f"encoder width {dim} is not vits/vitb/vitl (384/768/1024)")
    p = PRESETS[dim]
    depth = 1 + max(int(k.split(".")[2]) for k in sd if k.startswith("pretrained.blocks."))
    if depth != p["depth"]:
        raise SystemExit(f"width {dim} with {depth} blocks is not a released DAv2 size")
    grid = int(round((sd["pretrained.pos_embed"].shape[1] - 1) ** 0.5))
    return {
        "encoder": {
            "embed_dim": dim,
            "depth": depth,
            "heads": p["heads"],
            "mlp_hidden": sd["pretrained.blocks.0.mlp.fc1.weight"].shape[0],
            "patch": sd["pretrained.patch_embed.proj.weight"].shape[2],
            "pos_grid": grid,
            "layer_norm_eps": 1e-6,
            "taps": p["taps"],
        },
        "head": {
            "features": sd["depth_head.scratch.layer1_rn.weight"].shape[0],
            "out_channels": [sd[f"depth_head.projects.{i}.weight"].shape[0] for i in range(4)],
            "head_hidden": sd["depth_head.scratch.output_conv2.0.weight"].shape[0],
        },
        "output": output,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pth")
    ap.add_argument("out_dir")
    ap.add_argument("--metric", action="store_true", help="sigmoid x max depth output")
    ap.add_argument("--relative", action="store_true", help="ReLU (relative) output")
    ap.add_argument("--max-depth", type=float, help="metres (default by file name: hypersim 20, vkitti 80)")
    a = ap.parse_args()
    sd = torch.load(a.pth, map_location="cpu", weights_only=True)
    if "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]
    sd = {k.removeprefix("module."): v.float().contiguous() for k, v in sd.items()}
    name = os.path.basename(a.pth).lower()
    metric = a.metric or (not a.relative and "metric" in name)
    max_depth = a.max_depth or (20.0 if "hypersim" in name else 80.0)
    output = {"type": "metric", "max_depth": max_depth} if metric else {"type": "relative"}
    cfg = config_from_shapes(sd, output)
    os.makedirs(a.out_dir, exist_ok=True)
    tmp = os.path.join(a.out_dir, ".model.safetensors.tmp")
    save_file(hf_state_dict(sd), tmp, metadata={"format": "pt"})
    os.replace(tmp, os.path.join(a.out_dir, "model.safetensors"))
    with open(os.path.join(a.out_dir, "config.json"), "w") as f:
        json.dump(hf_config(cfg), f, indent=2)
    kind = f"metric, max depth {max_depth} m" if metric else "relative"
    print(f"{a.pth} -> {a.out_dir}: width {cfg['encoder']['embed_dim']}, {cfg['encoder']['depth']} blocks, {kind}")


if __name__ == "__main__":
    main()
