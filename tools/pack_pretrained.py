"""Packs the encoder of an odgpu pretraining run into the file odgpu embeds
(src/model/pretrained/tiny-synth.safetensors), with its config and provenance in the metadata.

The encoder is what the paper keeps from DINOv2 and freezes; odgpu train gives it a fresh DPT
head, as it does a DINOv2 backbone file. The `pretrained.*` tensors of the run's best.safetensors
(the epoch with the lowest validation AbsRel) are kept, as float32, unchanged, under DINOv2's own
names (`blocks.3.attn.qkv.weight`, without the prefix): the file is laid out as a DINOv2 backbone.

usage: python tools/pack_pretrained.py RUN_DIR OUT.safetensors "COMMAND" SECONDS
  RUN_DIR  the `odgpu train` run folder (best.safetensors, config.json, metrics.jsonl)
  COMMAND  the command lines that made the run (kept in the metadata as they are)
  SECONDS  the wall time of data generation and training
needs: numpy, safetensors
"""
import json
import os
import sys

from safetensors.numpy import load_file, save_file
from safetensors import safe_open


def main(run_dir, out, command, seconds):
    best = os.path.join(run_dir, "best.safetensors")
    with safe_open(best, "np") as f:
        meta = f.metadata()
    tensors = {k[len("pretrained."):]: v for k, v in load_file(best).items() if k.startswith("pretrained.")}
    assert tensors and len(tensors) < len(load_file(best)), "expected encoder and head tensors in the run"
    cfg = json.loads(meta["odgpu_config"])
    cfg["f_mean"] = None  # a run that fine-tunes on it computes its own
    records = [json.loads(l) for l in open(os.path.join(run_dir, "metrics.jsonl")) if l.strip()]
    epoch = int(meta["epoch"])
    rec = next(r for r in records if r["epoch"] == epoch)
    provenance = {
        "what": "the encoder of odgpu's tiny preset trained end to end by odgpu on synthetic street and "
        "orchard scenes; not a real-world model",
        "command": command,
        "seconds": float(seconds),
        "epoch": epoch,
        "step": int(meta["step"]),
        "train_config": json.load(open(os.path.join(run_dir, "config.json"))),
        "validation": {name: {k: m[k] for k in ("abs_rel", "d1", "rmse")} for name, m in rec["sets"].items()},
    }
    save_file(
        {k: v.astype("float32") for k, v in sorted(tensors.items())},
        out,
        metadata={"format": "pt", "odgpu_config": json.dumps(cfg), "odgpu_provenance": json.dumps(provenance)},
    )
    n = sum(v.size for v in tensors.values())
    print(f"{out}: {len(tensors)} encoder tensors, {n} values, {os.path.getsize(out)} bytes; epoch {epoch}, "
          f"validation {provenance['validation']}")


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    main(*sys.argv[1:])
