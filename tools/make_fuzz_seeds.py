"""Seed inputs of the fuzz corpora (fuzz/corpus/<loader>/seed_*): one small valid file per
loader, for libFuzzer to mutate. Needs numpy, safetensors and pillow.

    python tools/make_fuzz_seeds.py            # from the repository root
"""

import json
import os
import struct

import numpy as np
from PIL import Image
from safetensors.numpy import save_file

C = "fuzz/corpus"
FIX = "kernels_tests/fixtures/dav2_tiny/"
LOADERS = ["safetensors", "config_json", "depth_png", "depth_npy", "depth_pfm", "kitti_calib", "velodyne", "rig",
           "manifest"]
for name in LOADERS:
    os.makedirs(f"{C}/{name}", exist_ok=True)

# config.json: a Hugging Face one, and odgpu's own (a checkpoint's odgpu_config metadata).
with open(FIX + "original.safetensors", "rb") as f:
    n = struct.unpack("<Q", f.read(8))[0]
    meta = json.loads(f.read(n)).get("__metadata__", {})
with open(FIX + "hf/config.json") as f:
    open(f"{C}/config_json/seed_hf_config.json", "w").write(f.read())
open(f"{C}/config_json/seed_odgpu_config.json", "w").write(meta["odgpu_config"])

# Small checkpoints: original names, float32 and float16, with and without odgpu's config.
t = {"pretrained.cls_token": np.zeros((1, 1, 8), np.float32),
     "pretrained.blocks.0.norm1.weight": np.ones(8, np.float32),
     "depth_head.scratch.output_conv2.2.bias": np.zeros(1, np.float32)}
save_file(t, f"{C}/safetensors/seed_tiny.safetensors", metadata={"format": "pt"})
save_file({"pretrained.cls_token": np.zeros((1, 1, 8), np.float16)}, f"{C}/safetensors/seed_f16.safetensors",
          metadata={"format": "pt", "odgpu_config": meta["odgpu_config"]})

# Depth maps.
d = np.arange(12, dtype=np.float32).reshape(3, 4) * 1.5
Image.fromarray((d * 256).astype(np.uint16)).save(f"{C}/depth_png/seed_small.png")
np.save(f"{C}/depth_npy/seed_small.npy", d)
open(f"{C}/depth_pfm/seed_small.pfm", "wb").write(b"Pf\n4 3\n-1.0\n" + d[::-1].astype("<f4").tobytes())
open(f"{C}/depth_pfm/seed_big_endian.pfm", "wb").write(b"Pf\n4 3\n1.0\n" + d[::-1].astype(">f4").tobytes())

# KITTI raw calibration (2011_09_26), the two files split by a line "----".
cam = open("kernels_tests/fixtures/kitti_2011_09_26/calib_cam_to_cam.txt").read()
velo = open("kernels_tests/fixtures/kitti_2011_09_26/calib_velo_to_cam.txt").read()
open(f"{C}/kitti_calib/seed_2011_09_26.txt", "w").write(cam + "----\n" + velo)

# A Velodyne scan, a rig file as odgpu synth writes it, a manifest.
np.array([[10, 1, 0.5, 0.3], [20, -2, 1, 0.9], [5, 0, -1, 0.1]], np.float32).tofile(f"{C}/velodyne/seed_three.bin")
open(f"{C}/rig/seed_rig.txt", "w").write(
    "image_size: 384 288\n"
    "P_rect: 300 0 192 0 0 300 144 0 0 0 1 0\n"
    "T_cam_lidar_left: 0 -1 0 0.5 0 0 -1 0.2 1 0 0 -0.1\n"
    "T_cam_lidar_top: 0 -1 0 0 0 0 -1 -0.3 1 0 0 0\n")
open(f"{C}/manifest/seed_train.txt", "w").write(
    "# image sparse dense focal\na/0.png a/s0.png a/d0.png 721.5\nb/1.png b/s1.png - 300 # sparse only\n")
