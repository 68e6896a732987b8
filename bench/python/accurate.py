"""The accurate profile of tuned_chain.py: the reference chain tiltcam's
accuracy is judged against (issue 15), every part switchable so that each
one's share of the accuracy can be measured.

keyframe:  the frame remapped (undistorted) -> ORB on the platform's region
           -> kNN Hamming + ratio test against the reference's ORB ->
           homography (RANSAC) -> pose from the plane homography
refinement, --passes times from the last pose:
           the high-passed reference warped into the frame by the plane
           homography of the pose (pre-warp) -> the frame's gain fitted ->
           LK at good-to-track reference points (15-px windows) ->
           forward-backward check -> LM (solvePnP, iterative, from the pose)
           -> residual outliers dropped -> LM again.

With --geometry sensor the frame is never remapped: the reference is warped
straight into the sensor image (undistort -> homography -> distort, one
interpolation), LK runs in the sensor image and only the tracked points are
undistorted. The reference is always rectified once, at commissioning.
"""

import cv2
import numpy as np

from common import pose_from_plane_homography, tilt_deg, undistort_points

LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001)
# 8-bit images for LK: the high-passed values scaled to this many gray levels of one sigma around 128.
HP_SCALE_SIGMA = 28.0


def add_arguments(ap):
    g = ap.add_argument_group("accurate profile (the default)")
    g.add_argument("--geometry", choices=["rectified", "sensor"], default="rectified", help="LK on the remapped frame (rectified) or on the sensor image with the reference warped through the lens (sensor)")
    g.add_argument("--points", type=int, default=600, help="good-to-track reference points (goodFeaturesToTrack)")
    g.add_argument("--point-spacing", type=int, default=10, help="their minimum distance, px")
    g.add_argument("--lk-window", type=int, default=15)
    g.add_argument("--passes", type=int, default=2, help="refinement passes at least (each pre-warps by the last pose)")
    g.add_argument("--max-passes", type=int, default=6, help="more passes while the tilt still moves by over --converged-deg (a poor seed)")
    g.add_argument("--converged-deg", type=float, default=0.001)
    g.add_argument("--no-prewarp", dest="prewarp", action="store_false", help="LK from the reference as it is (translation-only windows absorb the perspective)")
    g.add_argument("--highpass-sigma", type=float, default=3.0, help="Gaussian sigma (px) of the high-pass (image minus its blur); 0 = off (a global gain and offset fit instead)")
    g.add_argument("--local-contrast", action="store_true", help="also divide the high-passed images by their local RMS (a per-pixel gain)")
    g.add_argument("--no-fb-check", dest="fb_check", action="store_false", help="skip the forward-backward check")
    g.add_argument("--fb-max", type=float, default=0.3, help="forward-backward disagreement limit, px")
    g.add_argument("--patch-error-factor", type=float, default=2.0, help="drop points whose LK patch difference exceeds this many times the frame's median (a window an occluder or glare covers in part); 0 = off")
    g.add_argument("--outlier-sigmas", type=float, default=3.0, help="LM residuals above this many robust sigmas are dropped before the last LM; 0 = off")
    g.add_argument("--interp", choices=["linear", "cubic"], default="linear", help="interpolation of the pre-warp")
    g.add_argument("--seed-features", type=int, default=300, help="ORB features per keyframe")
    g.add_argument("--seed-reference-features", type=int, default=1000)


def highpass(img_f, sigma):
    return img_f - cv2.GaussianBlur(img_f, (0, 0), sigma) if sigma > 0 else img_f


def local_contrast(hp, sigma):
    rms = np.sqrt(cv2.GaussianBlur(hp * hp, (0, 0), 2.0 * max(sigma, 1.0)))
    return hp / (rms + 1.0)


class Accurate:
    def __init__(self, ds, a):
        self.ds, self.a = ds, a
        K, dist, w, h = ds.K, ds.dist, ds.width, ds.height
        self.K, self.dist, self.w, self.h = K, dist, w, h
        self.map1, self.map2 = cv2.initUndistortRectifyMap(K, dist, None, K, (w, h), cv2.CV_32FC1)
        self.interp = cv2.INTER_CUBIC if a.interp == "cubic" else cv2.INTER_LINEAR
        ref_r = cv2.remap(ds.reference, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        self.h_ref = K @ np.column_stack([ds.r_ref[:, 0], ds.r_ref[:, 1], ds.t_ref])
        self.h_ref_inv = np.linalg.inv(self.h_ref)
        # Where the rectified image has sensor pixels behind it.
        covered = cv2.remap(np.full((h, w), 255, np.uint8), self.map1, self.map2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        level = self._level_mask() & covered
        margin = a.lk_window // 2 + 3 + int(np.ceil(2 * a.highpass_sigma))
        k = 2 * margin + 1
        grid_mask = cv2.erode(level, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        corners = cv2.goodFeaturesToTrack(ref_r, maxCorners=a.points, qualityLevel=0.01, minDistance=a.point_spacing, mask=grid_mask, blockSize=7)
        self.grid_ref = corners.reshape(-1, 2).astype(np.float64)
        pts, on = ds.plane_points(self.grid_ref)
        self.grid_ref, self.grid_pts = self.grid_ref[on], pts[on].astype(np.float64)
        # Keyframe seed: ORB of the rectified reference on the platform.
        orb_ref = cv2.ORB_create(nfeatures=a.seed_reference_features, nlevels=1, scoreType=cv2.ORB_HARRIS_SCORE, fastThreshold=8)
        kps, self.ref_desc = orb_ref.detectAndCompute(ref_r, level)
        self.ref_kp = np.float32([kp.pt for kp in kps])
        self.orb = cv2.ORB_create(nfeatures=a.seed_features, nlevels=1, scoreType=cv2.ORB_HARRIS_SCORE, fastThreshold=20)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        # Where keyframe features are looked for: the level platform grown by 60 px (~10 degrees of tilt).
        self.frame_mask = cv2.dilate(level, np.ones((121, 121), np.uint8))
        ref_f = ref_r.astype(np.float32)
        self.ref_hp = self._filter(ref_f)
        if a.highpass_sigma <= 0:
            m = grid_mask > 0
            self.ref_mean, self.ref_std = float(ref_f[m].mean()), float(ref_f[m].std())
        if a.geometry == "sensor":
            # Unit-depth rays of every sensor pixel (the lens undone), for the per-frame warp.
            uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1).reshape(-1, 1, 2)
            self.rays = undistort_points(uv, K, dist).reshape(h, w, 2)
        self.last = None

    def _level_mask(self):
        x0, x1, y0, y1 = self.ds.extent if self.ds.extent is not None else (-1e3, 1e3, -1e3, 1e3)
        corners = np.array([[x0, y0, 1], [x1, y0, 1], [x1, y1, 1], [x0, y1, 1]], np.float64).T
        px = self.h_ref @ corners
        px = (px[:2] / px[2]).T
        mask = np.zeros((self.h, self.w), np.uint8)
        cv2.fillPoly(mask, [np.int32(np.round(px))], 255)
        return mask

    def _filter(self, img_f):
        hp = highpass(img_f, self.a.highpass_sigma)
        return local_contrast(hp, self.a.highpass_sigma) if self.a.local_contrast else hp

    def _to8(self, img, scale, offset):
        return np.clip(img * scale + offset + 0.5, 0, 255).astype(np.uint8)

    def seed(self, rect):
        kps, desc = self.orb.detectAndCompute(rect, self.frame_mask)
        if desc is None or len(kps) < 8:
            return None
        knn = self.bf.knnMatch(desc, self.ref_desc, k=2)
        good = [p[0] for p in knn if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
        if len(good) < 12:
            return None
        fpx = np.float32([kps[m.queryIdx].pt for m in good])
        rpx = self.ref_kp[[m.trainIdx for m in good]]
        hm, inl = cv2.findHomography(rpx, fpx, cv2.RANSAC, 3.0)
        if hm is None or int(inl.sum()) < 12:
            return None
        return pose_from_plane_homography(self.K, hm @ self.h_ref)

    def _homography(self, rvec, tvec):
        r, _ = cv2.Rodrigues(rvec)
        hp = self.K @ np.column_stack([r[:, 0], r[:, 1], tvec.ravel()])
        return hp @ self.h_ref_inv  # reference rectified pixel -> frame rectified pixel

    def _template(self, hm):
        """The filtered reference as the frame sees it, in the frame's geometry, and the grid's prediction there."""
        grid = cv2.perspectiveTransform(self.grid_ref.reshape(-1, 1, 2), hm).reshape(-1, 2)
        if self.a.geometry == "rectified":
            if not self.a.prewarp:
                return self.ref_hp, self.grid_ref.copy(), grid
            return cv2.warpPerspective(self.ref_hp, hm, (self.w, self.h), flags=self.interp, borderMode=cv2.BORDER_REPLICATE), grid, grid
        # Sensor pixel -> its ray -> frame rectified pixel -> reference rectified pixel (H^-1).
        hn = np.linalg.inv(hm) @ self.K
        x, y = self.rays[..., 0], self.rays[..., 1]
        d = hn[2, 0] * x + hn[2, 1] * y + hn[2, 2]
        mx = ((hn[0, 0] * x + hn[0, 1] * y + hn[0, 2]) / d).astype(np.float32)
        my = ((hn[1, 0] * x + hn[1, 1] * y + hn[1, 2]) / d).astype(np.float32)
        tmpl = cv2.remap(self.ref_hp, mx, my, self.interp, borderMode=cv2.BORDER_REPLICATE)
        pred = self._distort(grid)
        return tmpl, pred, pred

    def _distort(self, rect_px):
        pts = cv2.undistortPoints(rect_px.reshape(-1, 1, 2), self.K, None).reshape(-1, 2)
        obj = np.column_stack([pts, np.ones(len(pts))])
        img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self.dist)
        return img.reshape(-1, 2)

    def refine(self, frame, rect, rvec, tvec):
        """--passes of pre-warp + LK + LM from (rvec, tvec). Returns (rvec, tvec, points, rms_px) or None."""
        a = self.a
        sensor = a.geometry == "sensor"
        image = frame if sensor else rect
        img_f = self._filter(image.astype(np.float32))
        win = (a.lk_window, a.lk_window)
        m = a.lk_window // 2 + 2
        out = None
        last_tilt = None
        for p in range(max(a.passes, a.max_passes, 1)):
            if p >= a.passes and last_tilt is not None and out is not None:
                t = tilt_deg(self.ds.r_ref, out[0])
                if max(abs(t[0] - last_tilt[0]), abs(t[1] - last_tilt[1])) <= a.converged_deg:
                    break
            if out is not None:
                last_tilt = tilt_deg(self.ds.r_ref, out[0])
            hm = self._homography(rvec, tvec)
            tmpl, p0, pred = self._template(hm)
            inside = (pred[:, 0] >= m) & (pred[:, 1] >= m) & (pred[:, 0] < self.w - m) & (pred[:, 1] < self.h - m)
            if inside.sum() < 30:
                return out
            ip = np.int32(np.round(pred[inside]))
            fv, tv = img_f[ip[:, 1], ip[:, 0]], tmpl[np.int32(np.round(p0[inside]))[:, 1], np.int32(np.round(p0[inside]))[:, 0]]
            if a.highpass_sigma > 0 or a.local_contrast:
                # Zero-mean images: the frame's gain against the reference, from their spreads at the points.
                gain = float(np.std(fv) / max(np.std(tv), 1e-6))
                if not 0.3 <= gain <= 3.0:
                    return out
                scale = HP_SCALE_SIGMA / max(float(np.std(fv)), 1e-6)
                t8, f8 = self._to8(tmpl, gain * scale, 128.0), self._to8(img_f, scale, 128.0)
            else:
                gain = float(np.std(fv) / max(np.std(tv), 1e-6))
                offset = float(np.mean(fv) - gain * np.mean(tv))
                t8, f8 = self._to8(tmpl, gain, offset), image
            p0f = p0[inside].astype(np.float32).reshape(-1, 1, 2)
            q = pred[inside].astype(np.float32).reshape(-1, 1, 2)
            levels = 1 if p == 0 else 0
            p1, st, err = cv2.calcOpticalFlowPyrLK(t8, f8, p0f, q.copy(), winSize=win, maxLevel=levels, criteria=LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=1e-4)
            ok = st.ravel() == 1
            if a.patch_error_factor > 0 and ok.any():
                e = err.ravel()
                ok &= e <= a.patch_error_factor * max(float(np.median(e[ok])), 0.5)
            if a.fb_check:
                pb, stb, _ = cv2.calcOpticalFlowPyrLK(f8, t8, p1, p0f.copy(), winSize=win, maxLevel=levels, criteria=LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=1e-4)
                ok &= (stb.ravel() == 1) & (np.sum((pb - p0f).reshape(-1, 2) ** 2, axis=1) <= a.fb_max ** 2)
            obj = self.grid_pts[inside][ok]
            img = p1.reshape(-1, 2)[ok].astype(np.float64)
            if len(obj) < 30:
                return out
            dist = self.dist if sensor else None
            rv, tv_ = rvec.copy(), tvec.copy()
            _, rv, tv_ = cv2.solvePnP(obj, img, self.K, dist, rv, tv_, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            if a.outlier_sigmas > 0:
                proj, _ = cv2.projectPoints(obj, rv, tv_, self.K, dist)
                res = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
                robust = 1.4826 * np.median(res)
                keep = res <= max(a.outlier_sigmas * robust, 0.05)
                if keep.sum() >= 30 and not keep.all():
                    obj, img = obj[keep], img[keep]
                    _, rv, tv_ = cv2.solvePnP(obj, img, self.K, dist, rv, tv_, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            proj, _ = cv2.projectPoints(obj, rv, tv_, self.K, dist)
            rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
            rvec, tvec = rv, tv_
            out = (rvec, tvec, len(obj), rms)
        return out

    def measure(self, frame, prior=None):
        rect = cv2.remap(frame, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        s = prior if prior is not None else self.seed(rect)
        if s is None:
            return None
        return self.refine(frame, rect, *s)

    def valid(self, r):
        return r is not None and r[2] >= 30 and r[3] <= 1.5
