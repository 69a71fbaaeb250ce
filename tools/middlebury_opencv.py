"""Middlebury 2014 Motorcycle (quarter resolution, as scikit-image bundles it) for odgpu stereo,
and OpenCV StereoSGBM's score on it for comparison.

    pip install scikit-image opencv-python-headless
    python tools/middlebury_opencv.py /tmp/motorcycle
    odgpu stereo --left /tmp/motorcycle/left.png --right /tmp/motorcycle/right.png \
        --output /tmp/motorcycle/odgpu.npy --max-disp 64 --truth /tmp/motorcycle/truth.pfm

Writes left.png, right.png and truth.pfm (float disparity, inf where there is no truth) and
prints OpenCV's bad-1, bad-2, EPE and density with the same definitions as odgpu (bad-k over
all truth pixels, a missing estimate counting as an error; EPE over estimated truth pixels).
OpenCV's parameters are the ones of its stereo_match sample: P1 = 8 cn bs^2, P2 = 32 cn bs^2,
blockSize 3, uniquenessRatio 10, speckleWindowSize 100, speckleRange 32, disp12MaxDiff 1.
"""
import os
import sys

import cv2
import numpy as np
import skimage.data as skd


def write_pfm(path, a):
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1.0\n" % (a.shape[1], a.shape[0]))
        f.write(np.ascontiguousarray(a[::-1].astype("<f4")).tobytes())


def score(est, truth):
    known = np.isfinite(truth) & (truth > 0)
    have = known & (est > 0)
    err = np.abs(est - truth)
    n = known.sum()
    bad = lambda t: 100.0 * ((known & ~have).sum() + (have & (err > t)).sum()) / n
    return bad(1), bad(2), err[have].mean(), 100.0 * have.sum() / n


def main(out):
    os.makedirs(out, exist_ok=True)
    left, right, disp = skd.stereo_motorcycle()
    cv2.imwrite(os.path.join(out, "left.png"), cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(os.path.join(out, "right.png"), cv2.cvtColor(right, cv2.COLOR_RGB2BGR))
    write_pfm(os.path.join(out, "truth.pfm"), disp.astype(np.float32))
    bs, cn = 3, 3
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=64, blockSize=bs, P1=8 * cn * bs * bs, P2=32 * cn * bs * bs,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=32,
    )
    d = sgbm.compute(left, right).astype(np.float32) / 16.0
    d[d <= 0] = 0
    b1, b2, epe, dens = score(d, disp)
    print(f"OpenCV {cv2.__version__} StereoSGBM on Motorcycle (quarter): bad-1 {b1:.2f} %, bad-2 {b2:.2f} %, "
          f"EPE {epe:.3f} px, density {dens:.1f} %")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "/tmp/motorcycle")
