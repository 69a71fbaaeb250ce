"""Seed inputs of the fuzz corpora (fuzz/corpus/<loader>/seed_*): one small valid file per
loader, for libFuzzer to mutate, and for images the hostile files a loader must refuse
(bomb_*: sizes past io::image's limits, refused before a pixel is decoded; exif_*: EXIF blocks
cut short or mangled, read as no orientation or refused). Needs numpy, safetensors and pillow.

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
# (Rerunning it rewrites seed_f16.safetensors with the same tensors and a reordered header.)
LOADERS = ["image", "safetensors", "config_json", "depth_png", "depth_npy", "depth_pfm", "kitti_calib", "velodyne", "rig",
           "manifest", "run_config", "metrics", "tuning"]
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

# Images: PNG (8- and 16-bit, grey, RGBA, an eXIf chunk) and JPEG (with an EXIF orientation).
import io
import zlib
rng = np.random.default_rng(0)
rgb = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
Image.fromarray(rgb).save(f"{C}/image/seed_rgb.png")
Image.fromarray(rgb).convert("RGBA").save(f"{C}/image/seed_rgba.png")
Image.fromarray((rng.integers(0, 65536, (4, 7))).astype(np.uint16)).save(f"{C}/image/seed_grey16.png")
exif6 = Image.Exif()
exif6[0x0112] = 6
Image.fromarray(rgb).save(f"{C}/image/seed_exif6.png", exif=exif6)
Image.fromarray(rgb).save(f"{C}/image/seed_exif6.jpg", exif=exif6, quality=90)
Image.fromarray(rgb).save(f"{C}/image/seed_plain.jpg", quality=90)


def png_chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png(w, h, depth, color, idat):
    ihdr = struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


# A header's claim alone (30 GB of RGB from 68 bytes), and a real decompression bomb: a 1-bit
# 20000 x 20000 image (400 megapixels, 4.8 GB as f32 RGB) whose zeros deflate to 49 KB.
open(f"{C}/image/bomb_claims_100000x100000.png", "wb").write(png(100000, 100000, 8, 2, zlib.compress(b"\0" * 16)))
row = b"\0" * (1 + 20000 // 8)
z = zlib.compressobj(9)
idat = b"".join(z.compress(row) for _ in range(20000)) + z.flush()
open(f"{C}/image/bomb_deflate_20000x20000.png", "wb").write(png(20000, 20000, 1, 0, idat))
# 16-bit RGBA at 12000 x 12000: 144 megapixels, 1.15 GB as decoded.
open(f"{C}/image/bomb_claims_12000x12000_rgba16.png", "wb").write(png(12000, 12000, 16, 6, zlib.compress(b"\0" * 64)))


# Within the size limits but too small to hold its claim (9000 x 9000 RGB from 68 bytes).
open(f"{C}/image/bomb_png_9000x9000_in_68_bytes.png", "wb").write(png(9000, 9000, 8, 2, zlib.compress(b"\0" * 16)))


def jpeg_claiming(w, h):
    """A small JPEG whose SOF0 frame header is rewritten to claim w x h."""
    b = io.BytesIO()
    Image.fromarray(rgb).save(b, "JPEG", quality=90)
    j = bytearray(b.getvalue())
    sof = j.index(b"\xff\xc0")
    j[sof + 5:sof + 9] = struct.pack(">HH", h, w)
    return bytes(j)


open(f"{C}/image/bomb_jpeg_65500x65500.jpg", "wb").write(jpeg_claiming(65500, 65500))
# (bomb_jpeg_8197x7430_in_693_bytes.jpg and bomb_jpeg_fuzzer_timeout.jpg are the fuzzer's: 700-byte
# JPEGs that zune-jpeg filled out to 61 megapixels, 5 s and 1.3 GB each, before check_can_hold.)
# EXIF blocks cut short and mangled: the APP1 segment's length past the file, the TIFF header
# cut, an orientation of 9 (no such value), an IFD offset pointing past the block.
j = open(f"{C}/image/seed_exif6.jpg", "rb").read()
app1 = j.index(b"\xff\xe1")
open(f"{C}/image/exif_app1_cut.jpg", "wb").write(j[:app1 + 20])
cut = bytearray(j)
cut[app1 + 2:app1 + 4] = struct.pack(">H", 0xFFFF)
open(f"{C}/image/exif_app1_length_past_end.jpg", "wb").write(bytes(cut))
exif9 = Image.Exif()
exif9[0x0112] = 9
Image.fromarray(rgb).save(f"{C}/image/exif_orientation_9.jpg", exif=exif9)
tiff = j.index(b"Exif\0\0") + 6
bad_ifd = bytearray(j)
bad_ifd[tiff + 4:tiff + 8] = b"\xff\xff\xff\x00" if bad_ifd[tiff] == ord("M") else b"\x00\xff\xff\xff"
open(f"{C}/image/exif_ifd_past_end.jpg", "wb").write(bytes(bad_ifd))

# A run folder's config.json and metrics.jsonl, as odgpu train writes them (a tiny synthetic run).
sets = [{"path": "data/train/street", "supervision": "dense"}, {"path": "data/train/orchard", "supervision": "sparse"}]
run_config = {
    "train": sets, "val": [{**d, "path": d["path"].replace("train", "val")} for d in sets], "model": "tiny",
    "max_depth": 80.0, "loss": "consistency", "silog": "paper", "loss_weights": "learned", "con_max_depth": None,
    "lr": 0.001, "weight_decay": 0.01, "t_max": 4.0, "eta_min": 1e-8, "lr_schedule": "epoch", "warmup_steps": 0,
    "clip": 1.0, "batch": 2, "micro_batch": 2, "epochs": 4, "crop": [84, 112], "augment": "paper", "seed": 0,
    "unfreeze_last": 0, "threads": 2, "save_every": 0,
    "train_files": [{"samples": 16, "bytes": 4351963, "hash": "ea92b78f5dffd7ce"},
                    {"samples": 16, "bytes": 2441998, "hash": "1a0a95c717e45d9f"}]}
open(f"{C}/run_config/seed_config.json", "w").write(json.dumps(run_config, indent=2))
m = {"d1": 0.5, "d2": 0.8, "d3": 0.9, "abs_rel": 0.2, "sq_rel": 1.5, "rmse": 5.0, "rmse_log": 0.3, "log10": 0.1,
     "silog": 0.25}
rec = {"step": 0, "epoch": 0, "loss": None, "alpha": 1.2, "beta": 1.2, "gamma": 0.5, "lr": 0.001, **m,
       "sets": {"orchard": m, "street": m}, "seconds": 1.6}
open(f"{C}/metrics/seed_metrics.jsonl", "w").write(
    json.dumps(rec) + "\n" + json.dumps({**rec, "step": 16, "epoch": 1, "loss": 0.4, "seconds": 8.5}) + "\n")
# A tuning file as odgpu tune writes it (format 1).
tuning = {"format": 1, "odgpu": "0.1.0",
          "device": {"name": "llvmpipe (LLVM 15.0.6, 256 bits)", "driver": "llvmpipe", "driver_info": "Mesa 22.3.6",
                     "backend": "Vulkan", "vendor": 65541, "device": 0, "subgroup_size": 8},
          "runs": [{"what": "vits 518x518, inference", "seconds": 59.0, "candidates_tried": 19}],
          "choices": [{"kernel": "gemm", "shape": 384, "config": "32x2", "ms": 10.5, "default_config": "32x2",
                       "default_ms": 10.5},
                      {"kernel": "attention", "shape": None, "config": "32", "ms": 3.0, "default_config": "32",
                       "default_ms": None}],
          "refused": [{"kernel": "conv", "config": "48x2", "why": "compile +56 MB"}]}
open(f"{C}/tuning/seed_tuning.json", "w").write(json.dumps(tuning, indent=2))
