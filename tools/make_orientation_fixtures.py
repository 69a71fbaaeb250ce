"""JPEGs carrying each of the 8 EXIF orientation values, for the tests of odgpu's image reader.

    python tools/make_orientation_fixtures.py [OUT_DIR]   (default kernels_tests/fixtures/orientation)

upright.png is a 48x32 (WxH) picture: a colour gradient with a white block in its top-left
corner. orientation-K.jpg stores that picture turned so that a viewer applying EXIF orientation K
shows it upright again (K = 1 stores it as it is). Each file is checked with PIL's own
ImageOps.exif_transpose before it is kept. Needs Pillow.
"""
import io
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

W, H = 48, 32

# What a viewer does for orientation K (PIL's exif_transpose table), and what undoes it.
SHOWN = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}
UNDO = {**SHOWN, 6: Image.Transpose.ROTATE_90, 8: Image.Transpose.ROTATE_270}


def upright():
    y, x = np.mgrid[0:H, 0:W]
    rgb = np.stack([x / (W - 1), y / (H - 1), 1 - x / (W - 1) * 0.5], axis=-1)
    rgb[:8, :8] = 1.0  # the top-left corner, to tell the eight apart
    return Image.fromarray((rgb * 255).round().astype(np.uint8))


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "kernels_tests/fixtures/orientation")
    out.mkdir(parents=True, exist_ok=True)
    up = upright()
    up.save(out / "upright.png")
    want = np.asarray(up, dtype=np.float64) / 255
    for k in range(1, 9):
        stored = up.transpose(UNDO[k]) if k in UNDO else up.copy()
        exif = Image.Exif()
        exif[0x0112] = k  # Orientation
        buf = io.BytesIO()
        stored.save(buf, "JPEG", quality=95, subsampling=0, exif=exif.tobytes())
        shown = ImageOps.exif_transpose(Image.open(io.BytesIO(buf.getvalue())))
        err = np.abs(np.asarray(shown, dtype=np.float64) / 255 - want).mean()
        assert shown.size == (W, H) and err < 0.02, (k, shown.size, err)
        (out / f"orientation-{k}.jpg").write_bytes(buf.getvalue())
        print(f"orientation-{k}.jpg: stored {stored.size[0]}x{stored.size[1]}, shown upright within {err:.4f}")


if __name__ == "__main__":
    main()
