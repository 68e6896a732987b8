#!/usr/bin/env python3
"""The study's chain in OpenCV-Python, on a DATASET.md directory, every image
on its own (no tracking): undistort (remap) -> ORB 1000 (OpenCV defaults:
8 levels) -> brute-force Hamming matching with cross-check against the
reference's ORB 1000 -> solvePnPRansac against the reference features' points
on the platform plane -> solvePnPRefineLM on the inliers -> tilt.

    /usr/bin/python3 bench/python/study_chain.py --dataset DIR

Prints one JSON object: per-image CPU and wall time (ms, p50/p90/p99/max; one
OpenCV thread, images decoded beforehand), valid count, RMS / max tilt error
against truth.csv (DATASET.md's convention).
"""

import argparse
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import Clock, Dataset, Errors, emit, one_thread, percentiles, tilt_deg  # noqa: E402

MIN_INLIERS = 30  # as tiltcam's [pose] min_inliers
WRONG_DEG = 0.5   # DATASET.md's valid_but_wrong threshold


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--features", type=int, default=1000)
    args = ap.parse_args()
    one_thread()
    ds = Dataset(args.dataset)
    map1, map2 = ds.undistort_maps()
    orb = cv2.ORB_create(nfeatures=args.features)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    # Commissioning (not timed): the reference's features on the platform.
    ref_rect = cv2.remap(ds.reference, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    ref_kps, ref_desc = orb.detectAndCompute(ref_rect, None)
    ref_px = np.float32([k.pt for k in ref_kps])
    ref_pts, on = ds.plane_points(ref_px)
    ref_desc, ref_pts = ref_desc[on], ref_pts[on]

    clock, errors = Clock(), Errors()
    valid = invalid = wrong = 0
    for img, (name, tx, ty, expect) in zip(ds.images, ds.rows):
        with clock:
            rect = cv2.remap(img, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            kps, desc = orb.detectAndCompute(rect, None)
            pose = None
            if desc is not None and len(kps) >= 4:
                matches = bf.match(desc, ref_desc)
                if len(matches) >= 6:
                    obj = np.float32([ref_pts[m.trainIdx] for m in matches])
                    imgp = np.float32([kps[m.queryIdx].pt for m in matches])
                    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, imgp, ds.K, None)
                    if ok and inl is not None and len(inl) >= MIN_INLIERS:
                        i = inl.reshape(-1)
                        rvec, tvec = cv2.solvePnPRefineLM(obj[i], imgp[i], ds.K, None, rvec, tvec)
                        pose = rvec
            tilt = tilt_deg(ds.r_ref, pose) if pose is not None else None
        if tilt is None:
            invalid += 1
            continue
        valid += 1
        if expect != "valid":
            wrong += 1
            continue
        ex, ey = tilt[0] - tx, tilt[1] - ty
        errors.add(ex, ey)
        wrong += abs(ex) > WRONG_DEG or abs(ey) > WRONG_DEG

    emit({
        "chain": "study (OpenCV-Python): remap, ORB %d x 8 levels, BFMatcher Hamming crossCheck, solvePnPRansac, solvePnPRefineLM" % args.features,
        "opencv": cv2.__version__,
        "dataset": os.path.abspath(args.dataset),
        "images": len(ds.images),
        "valid": valid,
        "invalid": invalid,
        "valid_but_wrong": wrong,
        **errors.summary(),
        "cpu_ms": percentiles(clock.cpu),
        "wall_ms": percentiles(clock.wall),
    })


if __name__ == "__main__":
    main()
