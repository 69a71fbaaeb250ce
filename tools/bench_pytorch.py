"""PyTorch's time per image for the same architecture `odgpu bench infer` times (Depth Anything V2,
random weights, no grad, float32 on the CPU), so benchmark figures can be quoted beside PyTorch's
on the same machine in the same run.

    python tools/bench_pytorch.py --preset vits --size 518 [--width 686] [--reps 3] [--threads 2]
        [--save vits_random.safetensors]
    python tools/bench_pytorch.py --train [--micro-batch 1] [--unfreeze-last 0] ...

Prints the median wall time of --reps forward passes after one warm-up, and the peak resident
memory of the process. --save writes the random weights in Depth Anything V2's own key layout,
so `odgpu infer --model` runs the very same network (for folder throughput beside PyTorch).

--train times what `odgpu bench train` times instead: one training step on a random batch with
the encoder frozen but for its last --unfreeze-last blocks, a SiLog loss on 5 % of the pixels,
gradient clipping and AdamW, split into forward, backward and optimiser.
"""
import argparse
import os
import resource
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from dav2_reference import DepthAnythingV2  # noqa: E402

# The presets of src/model/config.rs: embed_dim, depth, heads, taps, features, out_channels.
PRESETS = {
    "vits": (384, 12, 6, [2, 5, 8, 11], 64, [48, 96, 192, 384]),
    "vitb": (768, 12, 12, [2, 5, 8, 11], 128, [96, 192, 384, 768]),
    "vitl": (1024, 24, 16, [4, 11, 17, 23], 256, [256, 512, 1024, 1024]),
    "tiny": (64, 4, 1, [0, 1, 2, 3], 32, [16, 32, 64, 64]),
}


def config(name):
    d, depth, heads, taps, f, oc = PRESETS[name]
    return {
        "encoder": {
            "embed_dim": d,
            "depth": depth,
            "heads": heads,
            "mlp_hidden": 4 * d,
            "patch": 14,
            "pos_grid": 37,
            "layer_norm_eps": 1e-6,
            "taps": taps,
        },
        "head": {"features": f, "out_channels": oc, "head_hidden": 32},
        "output": {"type": "metric", "max_depth": 80.0},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="vits", choices=sorted(PRESETS))
    ap.add_argument("--size", type=int, default=518)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: PyTorch's choice)")
    ap.add_argument("--save", default=None, help="also write the random weights here (.safetensors)")
    ap.add_argument("--train", action="store_true", help="time a training step instead of a forward pass")
    ap.add_argument("--micro-batch", type=int, default=1)
    ap.add_argument("--unfreeze-last", type=int, default=0)
    a = ap.parse_args()
    width = a.width or a.size
    if a.size % 14 or width % 14:
        sys.exit(f"--size and --width must be multiples of 14, got {a.size}x{width}")
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = DepthAnythingV2(config(a.preset)).eval()
    if a.save:
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, a.save)
    if a.train:
        return train_step(model, a, width)
    x = torch.rand(1, 3, a.size, width)
    times = []
    with torch.no_grad():
        model(x)
        for _ in range(max(a.reps, 1)):
            t = time.perf_counter()
            model(x)
            times.append(time.perf_counter() - t)
    times.sort()
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"PyTorch {torch.__version__} CPU, {torch.get_num_threads()} threads: {a.preset} at {a.size}x{width}, "
        f"median of {len(times)}: {times[len(times) // 2]:.3f} s per image, peak RSS {rss_mib:.0f} MiB"
    )


def train_step(model, a, width):
    model.train()
    blocks = model.pretrained.blocks
    for p in model.pretrained.parameters():
        p.requires_grad_(False)
    for b in blocks[len(blocks) - a.unfreeze_last :] if a.unfreeze_last > 0 else []:
        for p in b.parameters():
            p.requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    n = a.micro_batch
    x = torch.rand(n, 3, a.size, width)
    target = torch.rand(n, a.size, width) * 20 + 1
    mask = torch.rand(n, a.size, width) < 0.05

    def step():
        t0 = time.perf_counter()
        pred = model(x)
        d = torch.log(pred[mask].clamp_min(1e-3)) - torch.log(target[mask])
        loss = 10 * torch.sqrt((d * d).mean() - 0.85 * d.mean() ** 2 + 1e-12)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=False)
        loss.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        t3 = time.perf_counter()
        return t1 - t0, t2 - t1, t3 - t2, t3 - t0

    step()
    runs = sorted((step() for _ in range(max(a.reps, 1))), key=lambda r: r[3])
    f, b, o, total = runs[len(runs) // 2]
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    trainable = sum(p.numel() for p in params)
    print(
        f"PyTorch {torch.__version__} CPU, {torch.get_num_threads()} threads: {a.preset} training step at "
        f"{a.size}x{width}, micro-batch {n}, last {a.unfreeze_last} encoder blocks unfrozen ({trainable} trainable "
        f"parameters), median of {len(runs)}: forward {f:.3f} s, backward {b:.3f} s, optimizer {o:.3f} s, "
        f"step {total:.3f} s, peak RSS {rss_mib:.0f} MiB"
    )


if __name__ == "__main__":
    main()
