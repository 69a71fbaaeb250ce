"""Writes the PyTorch reference of one odgpu training step (kernels_tests/train_parity.rs).

One step of the paper's method, computed in float64 by PyTorch on a tiny random Depth Anything V2
(the layout of dav2_reference.py) and a fixed batch of two samples:
  street  (dense):  sparse LiDAR-like labels on ~6 % of the pixels and a dense stereo-like map
                    with holes; focal length 300 px
  orchard (sparse): sparse labels only, a few of them beyond max_depth once mapped to the mean
                    canonical camera (so the validity rule is exercised); focal length 180 px
The focal lengths differ, so the mean canonical camera (f_mean = 240) rescales both samples'
labels, by 0.8 and 1.333.

The step is the one odgpu train takes with --augment none, --unfreeze-last 1, --batch 2
--micro-batch 2, --lr 1e-3: the network forward at the crop's size (the whole 56x70 image),
per-sample SiLog (the paper's form, lambda 0.3) against the canonical sparse and dense labels,
L = mean_b(alpha Ls_b + beta Ld_b + gamma ((Ls_b - Ld_b) / (Ls_b + Ld_b + 1e-6))^2) with only
alpha Ls_b for the sample without dense depth, the backward, clip_grad_norm_(1.0) over every
trainable tensor and the loss weights, torch.optim.AdamW (betas 0.9/0.999, eps 1e-8, weight
decay 0.01, none on the loss weights) and the loss weights' clamp to [0,2] x [0,2] x [0,1].

The files written are the inputs odgpu reads as they are (PNG images, uint16 PNG depth in m x 256,
two manifests, the model as float16 safetensors in original names with its config in the
metadata) and expected.safetensors with, for every trainable tensor NAME (PyTorch layout):
grad.NAME (before clipping) and after.NAME (the weights after the step; the four tensors of
the unused refinenet4.resConfUnit1 have no gradient and are left out); and loss,
losses.sparse, losses.dense (per sample), grad.loss_weights, grad_norm, clip_coef,
after.loss_weights. The AdamW moments after one step are (1 - beta1) g and (1 - beta2) g^2 of the
clipped gradient g = clip_coef grad; the script checks that against torch's optimiser state.

usage: python tools/make_train_step_fixture.py kernels_tests/fixtures/train_step
needs: torch, numpy, safetensors (no image library: the PNGs are written here)
"""
import json
import os
import struct
import sys
import zlib

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(__file__))
from make_model_fixtures import CFG, random_model  # noqa: E402  (the same tiny random DAv2)

H, W = 56, 70
FOCALS = (300.0, 180.0)
MAX_DEPTH, MIN_DEPTH, LAMBDA = 80.0, 1e-3, 0.3
LR, WEIGHT_DECAY, CLIP = 1e-3, 0.01, 1.0
START_WEIGHTS = (1.2, 1.2, 0.5)
UNFROZEN = "pretrained.blocks.3."
MEAN, STD = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])


def png(path, array):
    """A PNG of an HxWx3 uint8 (RGB) or HxW uint16 (grey, big-endian) array."""
    h, w = array.shape[:2]
    if array.dtype == np.uint8:
        colour, depth, rows = 2, 8, array.reshape(h, w * 3)
    else:
        colour, depth, rows = 0, 16, array.astype(">u2").view(np.uint8).reshape(h, w * 2)
    raw = b"".join(b"\0" + rows[y].tobytes() for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)))
        f.write(chunk(b"IDAT", zlib.compress(raw, 9)))
        f.write(chunk(b"IEND", b""))


def scene(seed):
    """An image (uint8 RGB) and a matching smooth depth (m): near ground at the bottom, far at the top."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = 3.0 + 45.0 * (1.0 - y / H) ** 2 + 4.0 * np.sin(x / 9.0 + seed) + rng.uniform(0, 1)
    chans = [0.5 + 0.3 * np.sin(x / (4 + c + seed) + depth / 6) * np.cos(y / (5 + c)) for c in range(3)]
    img = np.stack(chans, -1) + rng.normal(0, 0.03, size=(H, W, 3))
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8), depth


def sparse_of(depth, rng, fraction, far=()):
    """uint16 labels (m x 256) on a random `fraction` of the pixels, with a little noise; `far`
    pixels get the depths given (beyond the canonical max depth)."""
    mask = rng.uniform(size=depth.shape) < fraction
    d = np.where(mask, depth * (1 + rng.normal(0, 0.02, size=depth.shape)), 0.0)
    for (yy, xx), v in far:
        d[yy, xx] = v
    return np.clip(np.round(d * 256), 0, 65535).astype(np.uint16)


def silog(pred, gt_m):
    """The paper's per-sample SiLog over valid labels (odgpu's rule: MIN <= g <= MAX, p > 0)."""
    valid = (gt_m >= MIN_DEPTH) & (gt_m <= MAX_DEPTH) & (pred > 0)
    d = torch.log(pred[valid]) - torch.log(gt_m[valid])
    n = d.numel()
    return (d * d).sum() / (2 * n) - LAMBDA * d.sum() ** 2 / (2 * n * n)


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    # A spread of depths (about 12-18 m) with the sigmoid not saturated.
    model = random_model(spread=12.0, out_bias=-1.5)
    sd = {k: v.half().contiguous() for k, v in model.state_dict().items()}
    save_file(sd, os.path.join(out_dir, "model.safetensors"), metadata={"odgpu_config": json.dumps(CFG)})

    rng = np.random.default_rng(7)
    img0, depth0 = scene(1)
    img1, depth1 = scene(2)
    sparse0 = sparse_of(depth0, rng, 0.06)
    dense0 = np.where(rng.uniform(size=depth0.shape) < 0.9, np.round(depth0 * (1 + rng.normal(0, 0.01, size=depth0.shape)) * 256), 0)
    dense0 = dense0.astype(np.uint16)
    # 70 m at focal 180 is 93 m in the canonical camera (f_mean 240): outside max_depth.
    sparse1 = sparse_of(depth1, rng, 0.08, far=[((0, 3), 70.0), ((1, 40), 66.0), ((2, 11), 61.0)])
    for name, a in [("img0", img0), ("img1", img1), ("sparse0", sparse0), ("dense0", dense0), ("sparse1", sparse1)]:
        png(os.path.join(out_dir, f"{name}.png"), a)
    with open(os.path.join(out_dir, "street.txt"), "w") as f:
        f.write(f"img0.png sparse0.png dense0.png {FOCALS[0]:g}\n")
    with open(os.path.join(out_dir, "orchard.txt"), "w") as f:
        f.write(f"img1.png sparse1.png - {FOCALS[1]:g}\n")

    # The batch as odgpu's loader makes it with --augment none and a crop of the image's size.
    f_mean = sum(FOCALS) / 2
    x = np.stack([((im.astype(np.float64) / 255.0 - MEAN) / STD).transpose(2, 0, 1) for im in (img0, img1)])
    x = torch.from_numpy(x)
    canon = [f_mean / f for f in FOCALS]
    gt_sparse = [torch.from_numpy(s.astype(np.float64) / 256.0 * c) for s, c in zip((sparse0, sparse1), canon)]
    gt_dense = torch.from_numpy(dense0.astype(np.float64) / 256.0 * canon[0])

    model = model.double()
    trainable = []
    for name, p in model.named_parameters():
        p.requires_grad_(not name.startswith("pretrained.") or name.startswith(UNFROZEN))
        if p.requires_grad:
            trainable.append((name, p))
    weights = torch.tensor(START_WEIGHTS, dtype=torch.float64, requires_grad=True)
    model.train()
    pred = model(x)  # [2, H, W]
    ls = torch.stack([silog(pred[b], gt_sparse[b]) for b in range(2)])
    ld = silog(pred[0], gt_dense)
    r = (ls[0] - ld) / (ls[0] + ld + 1e-6)
    loss = ((weights[0] * ls[0] + weights[1] * ld + weights[2] * r * r) + weights[0] * ls[1]) / 2
    loss.backward()
    print(f"prediction {pred.min().item():.2f}..{pred.max().item():.2f} m; losses sparse {ls.tolist()}, "
          f"dense {ld.item():.6f}; total {loss.item():.6f}")

    params = [p for _, p in trainable] + [weights]
    # refinenet4.resConfUnit1 is built but unused (refinenet4 has no skip input), so has no
    # gradient; AdamW skips it, weight decay included, and so must odgpu.
    unused = [name for name, p in trainable if p.grad is None]
    assert unused == [f"depth_head.scratch.refinenet4.resConfUnit1.{c}.{k}" for c in ("conv1", "conv2") for k in ("weight", "bias")], unused
    trainable = [(name, p) for name, p in trainable if p.grad is not None]
    grads = {name: p.grad.detach().clone() for name, p in trainable}
    grad_w = weights.grad.detach().clone()
    norm = torch.nn.utils.clip_grad_norm_(params, CLIP)
    coef = min(1.0, CLIP / (norm.item() + 1e-6))
    assert coef < 1.0, f"gradient norm {norm.item()} under the clip: the fixture would not test clipping"
    opt = torch.optim.AdamW(
        [{"params": [p for _, p in trainable], "weight_decay": WEIGHT_DECAY}, {"params": [weights], "weight_decay": 0.0}],
        lr=LR,
        betas=(0.9, 0.999),
        eps=1e-8,
    )
    opt.step()
    with torch.no_grad():
        lo, hi = torch.zeros(3, dtype=torch.float64), torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64)
        weights.copy_(torch.maximum(torch.minimum(weights, hi), lo))
    # The moments the test derives from grad and clip_coef are torch's.
    for name, p in trainable:
        st = opt.state[p]
        g = grads[name] * coef
        assert torch.allclose(st["exp_avg"], 0.1 * g, rtol=1e-12, atol=1e-30), name
        assert torch.allclose(st["exp_avg_sq"], 0.001 * g * g, rtol=1e-12, atol=1e-30), name

    out = {
        "loss": loss.detach().reshape(1),
        "losses.sparse": ls.detach(),
        "losses.dense": ld.detach().reshape(1),
        "grad_norm": norm.detach().reshape(1),
        "clip_coef": torch.tensor([coef], dtype=torch.float64),
        "grad.loss_weights": grad_w,
        "after.loss_weights": weights.detach(),
    }
    for name, p in trainable:
        out[f"grad.{name}"] = grads[name]
        out[f"after.{name}"] = p.detach()
    out = {k: v.float().contiguous() for k, v in out.items()}
    save_file(out, os.path.join(out_dir, "expected.safetensors"), metadata={"f_mean": f"{f_mean}", "lr": f"{LR}"})
    n = sum(p.numel() for _, p in trainable)
    print(f"{len(trainable)} trainable tensors ({n} values), gradient norm {norm.item():.4f}, clip coefficient {coef:.4f}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "kernels_tests/fixtures/train_step")
