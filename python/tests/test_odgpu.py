"""The odgpu Python module against the odgpu command line on the committed fixtures (lavapipe in
CI): the same model and image give the same depth, the metrics equal `odgpu eval`'s JSON, stereo
and projection equal the CLI's files, and bad input raises with the CLI's messages.

The CLI binary is $ODGPU_BIN, else target/debug/odgpu or target/release/odgpu of the repository.
"""

import json
import os
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import odgpu

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "kernels_tests" / "fixtures" / "dav2_tiny"
MODEL = FIXTURES / "original.safetensors"
F_MEAN = 250.0  # the fixture has no mean canonical camera; one given, as the CLI's --f-mean
SIZE = 154  # the network input's lower bound (518 by default): small, for lavapipe's speed

# KITTI raw 2011_09_26's calibration (the values the KITTI devkit ships), shared with the Rust tests.
KITTI_CALIB = ROOT / "kernels_tests" / "fixtures" / "kitti_2011_09_26"
CAM_TO_CAM = (KITTI_CALIB / "calib_cam_to_cam.txt").read_text()
VELO_TO_CAM = (KITTI_CALIB / "calib_velo_to_cam.txt").read_text()


def cli_binary():
    env = os.environ.get("ODGPU_BIN")
    if env:
        return Path(env)
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "odgpu"
        if p.is_file():
            return p
    raise FileNotFoundError("no odgpu binary: build it (cargo build) or set ODGPU_BIN")


def cli(*args):
    r = subprocess.run([str(cli_binary()), *map(str, args)], capture_output=True, text=True)
    return r


def cli_ok(*args):
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    return r


def rgb_uint8(path):
    return np.asarray(Image.open(path).convert("RGB"))


@pytest.fixture(scope="module")
def model():
    return odgpu.Model(MODEL, f_mean=F_MEAN, input_size=SIZE)


def test_depth_equals_the_cli_with_and_without_a_focal_length(model, tmp_path):
    image = FIXTURES / "odd.png"
    frame = rgb_uint8(image)
    for focal in (None, 300.0):
        out = tmp_path / f"cli-{focal}.npy"
        args = ["infer", "--model", MODEL, "--f-mean", F_MEAN, "--input-size", SIZE, "--input", image, "--output", out]
        if focal is not None:
            args += ["--focal", focal]
        cli_ok(*args)
        ours = model.infer(frame, focal=focal)
        theirs = np.load(out)
        assert ours.dtype == np.float32 and ours.shape == frame.shape[:2] == theirs.shape
        np.testing.assert_array_equal(ours, theirs)
    # The focal length rescales: f / f_mean of the canonical depth.
    assert model.is_metric and model.f_mean == F_MEAN and model.input_size == SIZE
    # D = F_net / f_mean x the canonical depth: one factor for the whole image, linear in focal.
    ratio = model.infer(frame, focal=500.0) / model.infer(frame)
    np.testing.assert_allclose(ratio, ratio.flat[0], rtol=1e-5)
    np.testing.assert_allclose(model.infer(frame, focal=1000.0), 2 * model.infer(frame, focal=500.0), rtol=1e-6)
    # Without a mean camera in the model, a focal length changes nothing (the CLI says so).
    plain = odgpu.Model(MODEL, input_size=SIZE)
    assert plain.f_mean is None
    np.testing.assert_array_equal(plain.infer(frame, focal=500.0), plain.infer(frame))


def test_f16_equals_the_cli_at_f16_and_is_close_to_f32(model, tmp_path):
    image = FIXTURES / "odd.png"
    frame = rgb_uint8(image)
    out = tmp_path / "cli-f16.npy"
    args = ["infer", "--model", MODEL, "--f-mean", F_MEAN, "--input-size", SIZE, "--input", image, "--output", out]
    cli_ok(*args, "--precision", "f16")
    half = odgpu.Model(MODEL, f_mean=F_MEAN, input_size=SIZE, precision="f16")
    ours = half.infer(frame)
    np.testing.assert_array_equal(ours, np.load(out))
    full = model.infer(frame)
    rel = np.abs(ours / full - 1)
    assert 0 < rel.max() < 1e-2 and np.median(rel) < 1e-3, (np.median(rel), rel.max())
    with pytest.raises(ValueError, match="f32, f16"):
        odgpu.Model(MODEL, precision="f8")


def test_an_opencv_bgr_frame_float_and_grey_images(model):
    frame = rgb_uint8(FIXTURES / "square.png")
    reference = model.infer(frame)
    bgr = np.ascontiguousarray(frame[..., ::-1])  # as cv2.imread gives it
    np.testing.assert_array_equal(model.infer(bgr[..., ::-1]), reference)  # a negative-stride view
    np.testing.assert_array_equal(model.infer(frame.astype(np.float32) / 255), reference)
    rgba = np.dstack([frame, np.full(frame.shape[:2], 255, np.uint8)])
    np.testing.assert_array_equal(model.infer(rgba), reference)
    grey = frame[..., 1]
    np.testing.assert_array_equal(model.infer(grey), model.infer(np.dstack([grey] * 3)))


def test_a_batch_equals_the_images_one_by_one(model):
    frames = [rgb_uint8(FIXTURES / n) for n in ("odd.png", "wide.png", "square.png")]
    batch = model.infer_batch(frames, focal=[200.0, None, 350.0])
    assert len(batch) == 3
    for f, focal, d in zip(frames, [200.0, None, 350.0], batch):
        np.testing.assert_array_equal(d, model.infer(f, focal=focal))
    same = model.infer_batch(frames[:2], focal=250.0)
    np.testing.assert_array_equal(same[1], model.infer(frames[1], focal=250.0))
    with pytest.raises(ValueError, match="2 values for 3 images"):
        model.infer_batch(frames, focal=[1.0, 2.0])


def test_the_gil_is_released_while_the_gpu_works(model):
    frames = [rgb_uint8(FIXTURES / "odd.png")] * 6
    done = threading.Event()
    ticks = 0

    def work():
        model.infer_batch(frames)
        done.set()

    t = threading.Thread(target=work)
    start = time.perf_counter()
    t.start()
    while not done.is_set():
        ticks += 1
    t.join()
    took = time.perf_counter() - start
    # Holding the GIL, the call would leave this thread a switch interval (5 ms) now and then;
    # released, it counts freely the whole time.
    assert ticks > 20000 * took, (ticks, took)


def test_bad_input_raises_with_the_cli_s_message(model, tmp_path):
    missing = tmp_path / "missing.safetensors"
    with pytest.raises(odgpu.OdgpuError) as e:
        odgpu.Model(missing)
    r = cli("infer", "--model", missing, "--input", FIXTURES / "odd.png", "--output", tmp_path / "x.npy")
    assert r.returncode != 0
    assert str(missing) in str(e.value)
    assert f"error: {e.value}" in r.stderr, (str(e.value), r.stderr)
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}     ")
    with pytest.raises(odgpu.OdgpuError, match="broken.safetensors"):
        odgpu.Model(broken)
    frame = rgb_uint8(FIXTURES / "odd.png")
    with pytest.raises(ValueError, match="HxWx3"):
        model.infer(frame[..., :2])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        model.infer(frame.astype(np.float32))
    with pytest.raises(TypeError, match="int64"):
        model.infer(frame.astype(np.int64))
    with pytest.raises(TypeError, match="not a NumPy array"):
        model.infer([[1, 2, 3]])
    with pytest.raises(ValueError, match="empty"):
        model.infer(np.zeros((0, 5, 3), np.uint8))
    with pytest.raises(odgpu.OdgpuError, match="--focal -1 must be a positive"):
        model.infer(frame, focal=-1.0)
    with pytest.raises(odgpu.OdgpuError, match="no adapter|adapter"):
        odgpu.Model(MODEL, adapter="no-such-gpu-anywhere")
    with pytest.raises(odgpu.OdgpuError, match="missing.png"):
        odgpu.read_image(tmp_path / "missing.png")


def write_depth_png(path, metres):
    Image.fromarray(np.round(metres * 256).astype(np.uint16)).save(path)


def test_metrics_equal_the_cli_s_json(tmp_path):
    rng = np.random.default_rng(3)
    gt = rng.uniform(1, 60, (40, 52))
    gt[rng.random(gt.shape) < 0.6] = 0  # sparse, as LiDAR
    pred = gt * rng.uniform(0.8, 1.25, gt.shape) + rng.uniform(0.5, 3, gt.shape)
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    write_depth_png(tmp_path / "pred" / "0001.png", pred)
    write_depth_png(tmp_path / "gt" / "0001.png", gt)
    p, g = odgpu.read_depth(tmp_path / "pred" / "0001.png"), odgpu.read_depth(tmp_path / "gt" / "0001.png")
    for extra, kwargs in [([], {}), (["--max-depth", "30", "--crop", "garg"], {"max_depth": 30.0, "crop": "garg"})]:
        out = tmp_path / "m.json"
        cli_ok("eval", "--pred", tmp_path / "pred", "--gt", tmp_path / "gt", "--json", out, *extra)
        theirs = json.loads(out.read_text())
        ours = odgpu.metrics(p, g, **kwargs)
        assert set(ours) == {"d1", "d2", "d3", "abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog"}
        for k, v in ours.items():
            assert v == pytest.approx(theirs[k], rel=1e-12, abs=1e-12), k
    assert ours["abs_rel"] > 0.01
    with pytest.raises(ValueError, match="one size"):
        odgpu.metrics(p[:-1], g)
    with pytest.raises(ValueError, match="no valid pixel"):
        odgpu.metrics(p, np.zeros_like(g))
    with pytest.raises(ValueError, match="unknown crop"):
        odgpu.metrics(p, g, crop="square")


def test_stereo_equals_the_cli_and_finds_the_shift(tmp_path):
    rng = np.random.default_rng(7)
    texture = (rng.random((48, 96 + 6)) * 255).astype(np.uint8)
    left, right = texture[:, :-6], texture[:, 6:]  # every pixel 6 px to the left in the right image
    left_rgb, right_rgb = np.dstack([left] * 3), np.dstack([right] * 3)
    Image.fromarray(left_rgb).save(tmp_path / "l.png")
    Image.fromarray(right_rgb).save(tmp_path / "r.png")
    for kwargs, extra in [({}, []), ({"focal": 500.0, "baseline": 0.1}, ["--focal", "500", "--baseline", "0.1"])]:
        cli_ok("stereo", "--left", tmp_path / "l.png", "--right", tmp_path / "r.png", "--output",
               tmp_path / "d.npy", "--max-disp", 16, *extra)
        ours = odgpu.stereo(left_rgb, right_rgb, max_disp=16, **kwargs)
        np.testing.assert_array_equal(ours, np.load(tmp_path / "d.npy"))
    disparity = odgpu.stereo(left_rgb, right_rgb, max_disp=16)
    inner = disparity[8:-8, 24:-8]
    assert np.median(inner[inner > 0]) == pytest.approx(6.0, abs=0.25)
    assert ours[8:-8, 24:-8][inner > 0] == pytest.approx(500 * 0.1 / inner[inner > 0], rel=1e-5)
    with pytest.raises(ValueError, match="one size"):
        odgpu.stereo(left_rgb, right_rgb[:, 1:])
    with pytest.raises(ValueError, match="together"):
        odgpu.stereo(left_rgb, right_rgb, focal=500.0)


def test_projection_equals_the_cli(tmp_path):
    calib = KITTI_CALIB
    rng = np.random.default_rng(11)
    n = 20000
    pts = np.stack([rng.uniform(-5, 60, n), rng.uniform(-20, 20, n), rng.uniform(-2, 2, n), rng.random(n)], 1)
    pts = pts.astype(np.float32)
    pts.tofile(tmp_path / "scan.bin")
    for kwargs, extra in [({}, []), ({"max_range": 30.0, "occlusion_filter": True}, ["--max-range", "30", "--occlusion-filter"])]:
        cli_ok("project", "--calib-dir", calib, "--velo", tmp_path / "scan.bin", "--output", tmp_path / "s.npy", *extra)
        ours = odgpu.project(pts, calib=calib, **kwargs)
        theirs = np.load(tmp_path / "s.npy")
        assert ours.shape == (375, 1242)
        np.testing.assert_array_equal(ours, theirs)
        assert (ours > 0).sum() > 1000
    # The same camera as a matrix.
    full = odgpu.project(pts, calib=calib)
    p_rect = np.array(CAM_TO_CAM.split("P_rect_02: ")[1].split("\n")[0].split(), float).reshape(3, 4)
    r_rect = np.eye(4)
    r_rect[:3, :3] = np.array(CAM_TO_CAM.split("R_rect_00: ")[1].split("\n")[0].split(), float).reshape(3, 3)
    v = dict(line.split(":", 1) for line in VELO_TO_CAM.splitlines() if ":" in line)
    rt = np.eye(4)
    rt[:3, :3] = np.array(v["R"].split(), float).reshape(3, 3)
    rt[:3, 3] = np.array(v["T"].split(), float)
    by_matrix = odgpu.project(pts[:, :3], proj=p_rect @ r_rect @ rt, width=1242, height=375)
    # One product in NumPy, one in glam: a point on a pixel's edge may round the other way.
    assert (by_matrix == full).mean() > 0.999
    both = (by_matrix > 0) & (full > 0)
    np.testing.assert_allclose(by_matrix[both], full[both], rtol=1e-3)
    with pytest.raises(ValueError, match="Nx4"):
        odgpu.project(pts[:, :2], calib=calib)
    with pytest.raises(ValueError, match="width and height"):
        odgpu.project(pts, proj=p_rect)
    with pytest.raises(odgpu.OdgpuError, match="calib_cam_to_cam.txt"):
        odgpu.project(pts, calib=tmp_path)


def test_images_read_as_the_cli_reads_them():
    img = odgpu.read_image(FIXTURES / "odd.png")
    assert img.dtype == np.float32 and img.shape == rgb_uint8(FIXTURES / "odd.png").shape
    np.testing.assert_array_equal(img, rgb_uint8(FIXTURES / "odd.png").astype(np.float32) / 255)
    assert any(name for _, name, _, _ in odgpu.adapters())


def test_an_image_claiming_a_hundred_thousand_pixels_a_side_is_refused_and_python_lives():
    # A 68-byte PNG whose header claims 100000 x 100000 (30 GB of RGB): refused by its claim,
    # before a pixel is allocated, with the file and the size named; the process goes on.
    bomb = ROOT / "kernels_tests" / "fixtures" / "hostile" / "claims_100000x100000.png"
    with pytest.raises(odgpu.OdgpuError, match=r"claims_100000x100000.png: image too large.*100000 x 100000"):
        odgpu.read_image(bomb)
    assert odgpu.read_image(FIXTURES / "odd.png").dtype == np.float32


def test_a_phone_photo_is_read_the_way_it_is_shown():
    # Orientation 6 (a portrait phone photo): stored 32x48 on its side, shown as the 48x32 upright
    # picture (tools/make_orientation_fixtures.py), as PIL's exif_transpose and OpenCV show it.
    from PIL import ImageOps

    path = ROOT / "kernels_tests" / "fixtures" / "orientation" / "orientation-6.jpg"
    shown = odgpu.read_image(path)
    assert shown.shape == (32, 48, 3)
    pil = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"), np.float32) / 255
    assert np.abs(shown - pil).mean() < 0.01
    assert odgpu.read_image(path, ignore_orientation=True).shape == (48, 32, 3)
