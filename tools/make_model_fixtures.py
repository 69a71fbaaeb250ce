"""Writes the PyTorch parity fixtures for odgpu's model tests (kernels_tests/model_parity.rs).

A tiny random Depth Anything V2 (width 64, 2 heads of 32, 4 blocks, DPT features 16) is built
with the original module layout (dav2_reference.py), saved in both key layouts as float16
safetensors (the weights are rounded to float16 first, so both sides compute with the same
values in float32), checked against HuggingFace transformers' own implementation, and run on
three images through the original preprocessing:
  square  74x74  -> network 518x518 (position embedding not resized)
  wide    60x80  -> network 518x686 (resized)
  odd     53x97  -> network 518x952 (97 * 518/53 is not a multiple of 14 before rounding)
For each case the fixture keeps the full depth at the image's size and, for the network input,
the four encoder taps and the four fusion outputs, 1024 seeded samples (flat channels-last index
and value), which is enough to catch any layout or numerics error while staying small.

usage: python tools/make_model_fixtures.py kernels_tests/fixtures/dav2_tiny
needs: torch, numpy, safetensors, opencv-python-headless, transformers (for the cross-check)
"""
import json
import os
import sys

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(__file__))
from dav2_reference import DepthAnythingV2, hf_config, hf_state_dict, image2tensor  # noqa: E402

CFG = {
    "encoder": {
        "embed_dim": 64,
        "depth": 4,
        "heads": 2,
        "mlp_hidden": 256,
        "patch": 14,
        "pos_grid": 37,
        "layer_norm_eps": 1e-6,
        "taps": [0, 1, 2, 3],
    },
    "head": {"features": 16, "out_channels": [8, 16, 32, 64], "head_hidden": 32},
    "output": {"type": "metric", "max_depth": 80.0},
    "f_mean": None,
}
CASES = {"square": (74, 74), "wide": (60, 80), "odd": (53, 97)}
SAMPLES = 1024


def random_model(seed=0, spread=40.0, out_bias=None):
    """The random model: `spread` scales the last convolution's weight (spreading the sigmoid
    over a useful depth range) and `out_bias`, when given, sets its bias."""
    torch.manual_seed(seed)
    m = DepthAnythingV2(CFG)
    with torch.no_grad():
        for name, p in m.named_parameters():
            # Nothing left at 0 or 1, so that a swapped or skipped tensor changes the output.
            if name.endswith("gamma") or ("norm" in name and name.endswith("weight")):
                p.copy_(torch.empty_like(p).uniform_(0.5, 1.5))
            elif name.endswith("bias") or "token" in name or "pos_embed" in name:
                p.copy_(torch.randn_like(p) * 0.1)
            if name == "depth_head.scratch.output_conv2.2.weight":
                p.mul_(spread)
            if name == "depth_head.scratch.output_conv2.2.bias" and out_bias is not None:
                p.fill_(out_bias)
            p.copy_(p.half().float())
    return m.eval()


def image(h, w, seed):
    """A smooth colour image with some texture, as uint8 RGB."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    chans = []
    for c in range(3):
        f = rng.uniform(2, 9, size=2)
        ph = rng.uniform(0, 6.3, size=2)
        chans.append(0.5 + 0.35 * np.sin(f[0] * x * 6.3 + ph[0]) * np.cos(f[1] * y * 6.3 + ph[1]))
    img = np.stack(chans, -1) + rng.normal(0, 0.04, size=(h, w, 3))
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def sample(t_nhwc, rng):
    flat = t_nhwc.reshape(-1)
    idx = np.sort(rng.choice(flat.numel(), size=min(SAMPLES, flat.numel()), replace=False))
    return torch.from_numpy(idx.astype(np.int32)), flat[torch.from_numpy(idx)].contiguous()


def cross_check_transformers(model, out_dir):
    """transformers' DepthAnythingForDepthEstimation on the HF-layout weights must agree with the
    original layout on a square input (transformers resizes the position embedding without the
    0.1 offset, so non-square inputs are compared with the offset switched off)."""
    try:
        from transformers import DepthAnythingForDepthEstimation
    except ImportError:
        print("transformers not installed: cross-check skipped")
        return
    # from_pretrained, not load_state_dict: transformers 5 renames attention modules internally
    # and maps the published names on load, which is exactly what must keep working.
    hf, info = DepthAnythingForDepthEstimation.from_pretrained(
        os.path.join(out_dir, "hf"), output_loading_info=True, dtype=torch.float32
    )
    hf = hf.eval()
    assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), info
    no_offset = DepthAnythingV2(CFG, interpolate_offset=0.0).eval()
    no_offset.load_state_dict(model.state_dict())
    for h, w in [(518, 518), (518, 686)]:
        x = torch.randn(1, 3, h, w)
        with torch.no_grad():
            ref = (model if h == w else no_offset)(x)
            got = hf(pixel_values=x).predicted_depth
        err = (ref - got).abs().max().item()
        print(f"transformers vs original layout at {h}x{w}: max |diff| {err:.2e} m")
        assert err < 1e-4, err


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    model = random_model()
    sd = {k: v.half().contiguous() for k, v in model.state_dict().items()}
    # The original layout cannot say how many heads it has (odgpu assumes DINOv2's width of 64):
    # the config rides in the metadata, as in odgpu's own checkpoints.
    save_file(sd, os.path.join(out_dir, "original.safetensors"), metadata={"odgpu_config": json.dumps(CFG)})
    hf_dir = os.path.join(out_dir, "hf")
    os.makedirs(hf_dir, exist_ok=True)
    save_file(hf_state_dict(sd), os.path.join(hf_dir, "model.safetensors"))
    with open(os.path.join(hf_dir, "config.json"), "w") as f:
        json.dump(hf_config(CFG), f, indent=2)
    cross_check_transformers(model, out_dir)
    from PIL import Image

    for seed, (name, (h, w)) in enumerate(CASES.items()):
        rgb = image(h, w, seed)
        Image.fromarray(rgb).save(os.path.join(out_dir, f"{name}.png"))
        x = image2tensor(rgb)
        trace = []
        with torch.no_grad():
            net = model(x, trace)
            depth = torch.nn.functional.interpolate(net[:, None], (h, w), mode="bilinear", align_corners=True)[0, 0]
        ph, pw = x.shape[2] // 14, x.shape[3] // 14
        rng = np.random.default_rng(100 + seed)
        out = {"depth": depth.contiguous(), "net_size": torch.tensor([x.shape[2], x.shape[3]], dtype=torch.int32)}
        out["input.index"], out["input.value"] = sample(x.permute(0, 2, 3, 1).contiguous(), rng)
        for i, t in enumerate(trace[:4]):  # taps [1, N, D], already token-major
            out[f"tap{i}.index"], out[f"tap{i}.value"] = sample(t.contiguous(), rng)
        for k, t in zip([4, 3, 2, 1], trace[4:]):  # paths [1, F, h, w] -> channels last
            out[f"path{k}.index"], out[f"path{k}.value"] = sample(t.permute(0, 2, 3, 1).contiguous(), rng)
        out["net_depth.index"], out["net_depth.value"] = sample(net.contiguous(), rng)
        save_file(out, os.path.join(out_dir, f"{name}.safetensors"))
        print(f"{name}: image {h}x{w}, network {x.shape[2]}x{x.shape[3]} ({ph}x{pw} patches), "
              f"depth {depth.min():.3f}..{depth.max():.3f} m")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kernels_tests/fixtures/dav2_tiny")
