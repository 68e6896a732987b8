#!/usr/bin/env python3
"""A carefully tuned OpenCV-Python chain, the way DESIGN.md §3 measures it, on
a DATASET.md directory, in the sensor image as delivered (no remap per frame;
only points are undistorted):

keyframe:  ORB (1 level, few features) -> kNN Hamming + ratio test against
           the reference -> homography (RANSAC) on undistorted points -> pose
           from the plane homography -> refinement
tracked:   refinement from the last pose
refinement: a fixed grid of good-to-track reference points on the platform,
           predicted into the frame by the pose (with the lens distortion);
           the frame's gain and offset fitted to the reference on patches at
           the points and removed (LUT); pyramidal LK from the reference with
           a forward-backward check; solvePnPRefineLM (with the distortion)
           from the pose -> tilt.

Keyframe policy as tiltcam's [tracking]: a keyframe at least every 30 frames,
and at once when the tracks degrade (fewer than 40, reprojection RMS above
1 px) or no pose is known.

    /usr/bin/python3 bench/python/tuned_chain.py --dataset DIR               # every image a keyframe
    /usr/bin/python3 bench/python/tuned_chain.py --dataset DIR --sequence    # images in order, tracked between keyframes

Prints one JSON object: CPU / wall time per keyframe and per tracked frame (ms,
p50/p90/p99/max; one OpenCV thread, images decoded beforehand), valid counts
and RMS / max tilt error (DATASET.md's convention) per kind and overall.

OpenCV-Python's calcOpticalFlowPyrLK takes images only (no prebuilt pyramid),
so each LK call builds both pyramids, and the template's derivatives, again.
"""

import argparse
import csv
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import accurate  # noqa: E402
from common import Clock, Dataset, Errors, emit, one_thread, percentiles, pose_from_plane_homography, tilt_deg, undistort_points  # noqa: E402

WRONG_DEG = 0.5


class Tuned:
    def __init__(self, ds, args):
        self.ds, self.a = ds, args
        self.K, self.dist = ds.K, ds.dist
        self.win = (args.window, args.window)
        self.crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)
        ref = ds.reference
        h, w = ref.shape
        mask = self._platform_mask(shrink_px=args.window)
        # Commissioning (not timed): reference ORB features on the platform, with their plane points.
        orb_ref = cv2.ORB_create(nfeatures=args.reference_features, nlevels=1, scoreType=cv2.ORB_HARRIS_SCORE, fastThreshold=args.fast)
        kps, desc = orb_ref.detectAndCompute(ref, mask)
        px = np.float32([k.pt for k in kps]).reshape(-1, 1, 2)
        rect = undistort_points(px, self.K, self.dist, P=self.K).reshape(-1, 2)
        pts, on = ds.plane_points(rect)
        self.ref_desc, self.ref_rect = desc[on], rect[on]
        self.orb = cv2.ORB_create(nfeatures=args.features, nlevels=1, scoreType=cv2.ORB_HARRIS_SCORE, fastThreshold=args.fast)
        # Where the platform can be at up to ~10 degrees of tilt: the level
        # platform's region grown by --frame-mask-px (the floor's texture
        # would otherwise take most of a small feature budget).
        self.frame_mask = None
        if args.frame_mask_px > 0:
            level = self._platform_mask(shrink_px=0)
            k = 2 * args.frame_mask_px + 1
            self.frame_mask = cv2.dilate(level, np.ones((k, k), np.uint8))
        if args.matcher == "flann":
            # LSH index of the reference descriptors, built once.
            self.bf = cv2.FlannBasedMatcher(dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1), dict(checks=32))
            self.bf.add([self.ref_desc])
            self.bf.train()
        else:
            self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        # Reference plane homography: plane (x, y, 1) -> reference rectified pixel.
        self.h_ref = self.K @ np.column_stack([ds.r_ref[:, 0], ds.r_ref[:, 1], ds.t_ref])
        # The LK grid: good-to-track reference points spread over the platform.
        corners = cv2.goodFeaturesToTrack(ref, maxCorners=args.tracks, qualityLevel=0.01, minDistance=args.min_distance, mask=mask, blockSize=7)
        gpx = corners.reshape(-1, 2).astype(np.float32)
        grect = undistort_points(gpx.reshape(-1, 1, 2), self.K, self.dist, P=self.K).reshape(-1, 2)
        gpts, gon = ds.plane_points(grect)
        self.grid_px = gpx[gon].reshape(-1, 1, 2).copy()
        self.grid_pts = gpts[gon].astype(np.float64)
        self.ref = ref
        # Patch offsets for the gain fit: 9x9, every other pixel.
        d = np.arange(-4, 5, 2)
        self.dy, self.dx = [a.ravel() for a in np.meshgrid(d, d, indexing="ij")]
        t = self._patches(ref, self.grid_px.reshape(-1, 2))
        self.t_mean, self.t_std = float(t.mean()), float(t.std())
        self.w, self.h = w, h
        # The work area: where the platform can be (the level platform's
        # bounding box grown by --roi-px); ORB and LK run on this view only.
        x, y, bw, bh = cv2.boundingRect(self._platform_mask(shrink_px=0)) if args.roi_px >= 0 else (0, 0, w, h)
        g = max(args.roi_px, 0)
        self.x0, self.y0 = max(x - g, 0), max(y - g, 0)
        self.x1, self.y1 = min(x + bw + g, w), min(y + bh + g, h)
        self.off = np.float32([self.x0, self.y0])
        self.ref_roi = np.ascontiguousarray(ref[self.y0:self.y1, self.x0:self.x1])
        self.grid_roi = (self.grid_px - self.off).astype(np.float32)
        self.last = None  # (rvec, tvec) of the last valid pose

    def _platform_mask(self, shrink_px):
        x0, x1, y0, y1 = self.ds.extent if self.ds.extent is not None else (-1e3, 1e3, -1e3, 1e3)
        edge = np.linspace(0.0, 1.0, 40)
        poly = np.concatenate([
            np.column_stack([x0 + (x1 - x0) * edge, np.full(40, y0)]),
            np.column_stack([np.full(40, x1), y0 + (y1 - y0) * edge]),
            np.column_stack([x1 - (x1 - x0) * edge, np.full(40, y1)]),
            np.column_stack([np.full(40, x0), y1 - (y1 - y0) * edge]),
        ])
        obj = np.column_stack([poly, np.zeros(len(poly))])
        rv, _ = cv2.Rodrigues(self.ds.r_ref)
        img, _ = cv2.projectPoints(obj, rv, self.ds.t_ref, self.K, self.dist)
        mask = np.zeros((self.ds.height, self.ds.width), np.uint8)
        cv2.fillPoly(mask, [np.int32(np.round(img.reshape(-1, 2)))], 255)
        return cv2.erode(mask, np.ones((2 * shrink_px + 1, 2 * shrink_px + 1), np.uint8))

    def _patches(self, img, pts):
        x = np.clip(np.rint(pts[:, 0]).astype(np.int32)[:, None] + self.dx, 0, img.shape[1] - 1)
        y = np.clip(np.rint(pts[:, 1]).astype(np.int32)[:, None] + self.dy, 0, img.shape[0] - 1)
        return img[y, x].astype(np.float32)

    def refine(self, frame, rvec, tvec):
        """LK from the reference at the grid points predicted by (rvec, tvec),
        then LM from that pose. Returns (rvec, tvec, tracks, rms_px) or None."""
        pred, _ = cv2.projectPoints(self.grid_pts, rvec, tvec, self.K, self.dist)
        pred = pred.astype(np.float32)
        m = 6.0
        inside = (pred[:, 0, 0] >= self.x0 + m) & (pred[:, 0, 1] >= self.y0 + m) & (pred[:, 0, 0] < self.x1 - m) & (pred[:, 0, 1] < self.y1 - m)
        f = self._patches(frame, pred.reshape(-1, 2)[inside])
        if f.size < 16 or f.std() < 4.0:
            return None  # a flat view: not the platform
        gain = float(f.std()) / self.t_std
        if not (0.5 <= gain <= 2.0):
            return None
        offset = float(f.mean()) - gain * self.t_mean
        lut = np.clip(np.rint((np.arange(256) - offset) / gain), 0, 255).astype(np.uint8)
        adj = cv2.LUT(frame[self.y0:self.y1, self.x0:self.x1], lut)
        # LK in the work area's coordinates.
        p0, q = self.grid_roi, pred - self.off
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.ref_roi, adj, p0, q.copy(), winSize=self.win, maxLevel=self.a.levels, criteria=self.crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=1e-4)
        ok = (st.ravel() == 1) & inside
        if self.a.fb:
            guess = (p1 - (q - p0)).astype(np.float32)
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(adj, self.ref_roi, p1, guess, winSize=self.win, maxLevel=self.a.levels, criteria=self.crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=1e-4)
            ok &= (stb.ravel() == 1) & (np.sum((pb - p0).reshape(-1, 2) ** 2, axis=1) <= 0.25)
        n = int(ok.sum())
        if n < 6:
            return None
        obj, img = self.grid_pts[ok], (p1[ok] + self.off).astype(np.float64)
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, self.K, self.dist, rvec.copy(), tvec.copy())
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, self.dist)
        rms = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=2))))
        return rvec, tvec, n, rms

    def seed(self, frame):
        """Keyframe: ORB + ratio-tested matches -> homography -> pose."""
        roi = frame[self.y0:self.y1, self.x0:self.x1]
        mask = None if self.frame_mask is None else self.frame_mask[self.y0:self.y1, self.x0:self.x1]
        kps, desc = self.orb.detectAndCompute(roi, mask)
        if desc is None or len(kps) < 8:
            return None
        knn = self.bf.knnMatch(desc, k=2) if self.a.matcher == "flann" else self.bf.knnMatch(desc, self.ref_desc, k=2)
        good = [p[0] for p in knn if len(p) == 2 and p[0].distance < self.a.ratio * p[1].distance]
        if len(good) < 12:
            return None
        fpx = (np.float32([kps[m.queryIdx].pt for m in good]) + self.off).reshape(-1, 1, 2)
        frect = undistort_points(fpx, self.K, self.dist, P=self.K)
        rrect = self.ref_rect[[m.trainIdx for m in good]].reshape(-1, 1, 2)
        hm, inl = cv2.findHomography(rrect, frect, cv2.RANSAC, 3.0)
        if hm is None or int(inl.sum()) < 12:
            return None
        return pose_from_plane_homography(self.K, hm @ self.h_ref)

    def valid(self, r):
        return r is not None and r[2] >= 30 and r[3] <= 1.5

    def measure(self, frame, prior=None):
        s = prior if prior is not None else self.seed(frame)
        return self.refine(frame, *s) if s is not None else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--sequence", action="store_true", help="images in order: track between keyframes")
    ap.add_argument("--profile", choices=["accurate", "fast"], default="accurate", help="accurate: the reference chain of issue 15 (bench/python/accurate.py); fast: the sensor-frame chain of issue 7, for CPU comparisons (the options below)")
    ap.add_argument("--per-image", metavar="FILE.csv", help="write one row per image: file, truth, measured, error, valid, points")
    ap.add_argument("--features", type=int, default=300, help="ORB features per keyframe (1 level)")
    ap.add_argument("--reference-features", type=int, default=600)
    ap.add_argument("--fast", type=int, default=20, help="FAST threshold")
    ap.add_argument("--ratio", type=float, default=0.8)
    ap.add_argument("--matcher", choices=["bf", "flann"], default="bf", help="brute-force Hamming, or a FLANN LSH index of the reference")
    ap.add_argument("--frame-mask-px", type=int, default=0, help="detect keyframe features only within this many pixels of the level platform (0: everywhere)")
    ap.add_argument("--tracks", type=int, default=120, help="LK grid points")
    ap.add_argument("--min-distance", type=int, default=18)
    ap.add_argument("--roi-px", type=int, default=40, help="work only on the level platform's bounding box grown by this many pixels (-1: the whole image)")
    ap.add_argument("--window", type=int, default=9)
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--max-interval", type=int, default=30)
    ap.add_argument("--no-fb", dest="fb", action="store_false", help="skip the forward-backward check")
    accurate.add_arguments(ap)
    args = ap.parse_args()
    one_thread()
    ds = Dataset(args.dataset)
    ch = accurate.Accurate(ds, args) if args.profile == "accurate" else Tuned(ds, args)

    clocks = {"keyframe": Clock(), "tracked": Clock()}
    errors = {"keyframe": Errors(), "tracked": Errors(), "all": Errors()}
    counts = {k: {"frames": 0, "valid": 0} for k in clocks}
    wrong = 0
    rows = []
    since_key, want_key = 0, True
    for img, (name, tx, ty, expect) in zip(ds.images, ds.rows):
        key = not args.sequence or want_key or ch.last is None or since_key + 1 >= args.max_interval
        kind = "keyframe" if key else "tracked"
        with clocks[kind]:
            r = ch.measure(img, None if key else ch.last)
            ok = ch.valid(r)
            tilt = tilt_deg(ds.r_ref, r[0]) if ok else None
        since_key = 0 if key else since_key + 1
        counts[kind]["frames"] += 1
        if ok:
            ch.last = (r[0], r[1])
        rows.append((name, tx, ty, tilt, ok, r[2] if r is not None else 0))
        # Degraded tracks: the next frame is a keyframe.
        want_key = not ok or r[2] < 40 or r[3] > 1.0
        if not ok:
            continue
        counts[kind]["valid"] += 1
        if expect != "valid":
            wrong += 1
            continue
        ex, ey = tilt[0] - tx, tilt[1] - ty
        errors[kind].add(ex, ey)
        errors["all"].add(ex, ey)
        wrong += abs(ex) > WRONG_DEG or abs(ey) > WRONG_DEG

    if args.per_image:
        write_per_image(args.per_image, rows)
    if args.profile == "accurate":
        a = args
        chain = ("accurate (OpenCV-Python): %s frames; keyframe ORB %d x 1 level + ratio + RANSAC homography seed; %d pass(es) of LK on %d good-to-track points, %d-px windows, %s, %s, %s; LM (solvePnP) with residual outliers dropped"
                 % (a.geometry, a.seed_features, a.passes, len(ch.grid_pts), a.lk_window, "reference pre-warped" if a.prewarp else "no pre-warp",
                    "high-pass sigma %g%s" % (a.highpass_sigma, " + local contrast" if a.local_contrast else "") if a.highpass_sigma > 0 else "global gain/offset fit",
                    "forward-backward %g px" % a.fb_max if a.fb_check else "no forward-backward check"))
    else:
        chain = "tuned (OpenCV-Python): sensor frames; keyframe ORB %d x 1 level + ratio + homography seed, then LK refinement with gain/offset fit + solvePnPRefineLM; tracked frames: the refinement from the last pose" % args.features
    out = {
        "chain": chain,
        "profile": args.profile,
        "opencv": cv2.__version__,
        "dataset": os.path.abspath(args.dataset),
        "sequence": args.sequence,
        "images": len(ds.images),
        "grid_points": int(len(ch.grid_pts)),
        "valid": counts["keyframe"]["valid"] + counts["tracked"]["valid"],
        "valid_but_wrong": wrong,
        **errors["all"].summary(),
    }
    for k in clocks:
        out[k] = {**counts[k], **errors[k].summary(), "cpu_ms": percentiles(clocks[k].cpu), "wall_ms": percentiles(clocks[k].wall)}
    emit(out)


def write_per_image(path, rows):
    """The columns of `tiltcam eval --per-image` that this chain has."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "tilt_x_deg", "tilt_y_deg", "meas_x_deg", "meas_y_deg", "err_x_deg", "err_y_deg", "valid", "inliers"])
        for name, tx, ty, tilt, ok, n in rows:
            mx, my = tilt if tilt is not None else ("", "")
            ex = "%.6f" % (tilt[0] - tx) if ok and tx is not None else ""
            ey = "%.6f" % (tilt[1] - ty) if ok and ty is not None else ""
            fmt = lambda v: "%.6f" % v if isinstance(v, float) else ""  # noqa: E731
            w.writerow([name, fmt(tx), fmt(ty), fmt(mx), fmt(my), ex, ey, int(ok), n])


if __name__ == "__main__":
    main()
