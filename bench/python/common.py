"""What both OpenCV-Python chains share: reading a DATASET.md directory, the
plane geometry of the reference, the tilt convention, and the timing summary.

Images are decoded before any timing starts (DATASET.md: time_ms excludes
decoding), and OpenCV runs on one thread (cv2.setNumThreads(1)), as tiltcam's
stages do.
"""

import csv
import json
import math
import os
import time

import cv2
import numpy as np


def _matrix(node):
    """An opencv-matrix node, or a ROS camera_info {rows, cols, data} map."""
    m = node.mat()
    if m is not None:
        return np.asarray(m, dtype=np.float64)
    rows, cols = int(node.getNode("rows").real()), int(node.getNode("cols").real())
    data = node.getNode("data")
    vals = [data.at(i).real() for i in range(data.size())]
    return np.asarray(vals, dtype=np.float64).reshape(rows, cols)


def _seq(node):
    return np.asarray([node.at(i).real() for i in range(node.size())], dtype=np.float64)


class Dataset:
    def __init__(self, root):
        self.root = root
        fs = cv2.FileStorage(os.path.join(root, "camera.yaml"), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise SystemExit(f"{root}/camera.yaml: cannot be read")
        self.K = _matrix(fs.getNode("camera_matrix"))
        self.dist = _matrix(fs.getNode("distortion_coefficients")).reshape(-1)
        self.width = int(fs.getNode("image_width").real())
        self.height = int(fs.getNode("image_height").real())
        fs.release()
        fs = cv2.FileStorage(os.path.join(root, "reference.yaml"), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise SystemExit(f"{root}/reference.yaml: cannot be read")
        self.reference_path = os.path.join(root, fs.getNode("image").string())
        self.r_ref, _ = cv2.Rodrigues(_seq(fs.getNode("plane_rvec")))
        self.t_ref = _seq(fs.getNode("plane_tvec"))
        ext = fs.getNode("platform_extent")
        self.extent = _seq(ext) if not ext.empty() else None
        fs.release()
        self.reference = self._gray(self.reference_path)
        self.rows = []
        with open(os.path.join(root, "truth.csv"), newline="") as f:
            for line, row in enumerate(csv.DictReader(f), start=2):
                try:
                    expect = (row.get("expect") or "valid").strip()
                    tx = float(row["tilt_x_deg"]) if expect == "valid" else None
                    ty = float(row["tilt_y_deg"]) if expect == "valid" else None
                except (KeyError, ValueError) as e:
                    raise SystemExit(f"{root}/truth.csv:{line}: {e}")
                self.rows.append((row["file"], tx, ty, expect))
        # Decoded once, before any timing.
        self.images = [self._gray(os.path.join(root, r[0])) for r in self.rows]

    def _gray(self, path):
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SystemExit(f"{path}: cannot be read")
        if img.shape != (self.height, self.width):
            raise SystemExit(f"{path}: {img.shape[1]}x{img.shape[0]}, camera.yaml says {self.width}x{self.height}")
        return img

    def undistort_maps(self):
        """The same fixed-point table tiltcam's undistort stage builds."""
        return cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, (self.width, self.height), cv2.CV_16SC2)

    def plane_points(self, rect_px):
        """Undistorted pixels of the level reference -> points on the platform
        plane (platform frame, z = 0), and whether each is on the platform."""
        px = np.asarray(rect_px, dtype=np.float64).reshape(-1, 2)
        rays = np.linalg.solve(self.K, np.vstack([px.T, np.ones(len(px))]))  # 3 x n
        n = self.r_ref[:, 2]  # plane normal in the camera frame
        lam = (n @ self.t_ref) / (n @ rays)
        pc = rays * lam
        pp = self.r_ref.T @ (pc - self.t_ref[:, None])
        pts = pp.T.copy()
        pts[:, 2] = 0.0
        ok = lam > 0
        if self.extent is not None:
            x0, x1, y0, y1 = self.extent
            ok &= (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        return pts.astype(np.float32), ok


# cv2.undistortPoints stops after 5 fixed-point iterations: with the study's
# lens (k2 3.84) that leaves 1.5 px of error in the image corners. Iterate to
# convergence instead.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def undistort_points(px, K, dist, P=None):
    """Sensor pixels (N x 1 x 2) -> normalised coordinates, or pixels of P; exact to 1e-9 px."""
    return cv2.undistortPointsIter(np.asarray(px, np.float64).reshape(-1, 1, 2), K, dist, None, P, UNDISTORT_CRITERIA)


def tilt_deg(r_ref, rvec):
    """DATASET.md's convention: R_rel = R_ref^T R_t, g = R_rel^T e_z."""
    r_t, _ = cv2.Rodrigues(rvec)
    r_rel = r_ref.T @ r_t
    g = r_rel.T @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.atan2(g[1], g[2])), math.degrees(math.atan2(-g[0], math.hypot(g[1], g[2])))


def pose_from_plane_homography(K, h_plane):
    """Pose (rvec, tvec) from a homography plane (x_p, y_p, 1) -> pixel."""
    m = np.linalg.solve(K, h_plane)
    lam = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    if m[2, 2] < 0:  # the plane in front of the camera
        lam = -lam
    r1, r2, t = m[:, 0] * lam, m[:, 1] * lam, m[:, 2] * lam
    u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    rvec, _ = cv2.Rodrigues(r)
    return rvec, t.reshape(3, 1)


def percentiles(xs):
    if not xs:
        return {"mean": None, "p50": None, "p90": None, "p99": None, "max": None, "count": 0}
    a = np.asarray(xs, dtype=np.float64)
    return {
        "mean": round(float(a.mean()), 3),
        "p50": round(float(np.percentile(a, 50)), 3),
        "p90": round(float(np.percentile(a, 90)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "count": int(len(a)),
    }


class Errors:
    """RMS / max error over frames that came out valid with expect=valid."""

    def __init__(self):
        self.ex, self.ey = [], []

    def add(self, ex, ey):
        self.ex.append(ex)
        self.ey.append(ey)

    def summary(self):
        if not self.ex:
            return {"rms_deg": None, "max_abs_deg": None, "median_abs_deg": None, "count": 0}
        x, y = np.asarray(self.ex), np.asarray(self.ey)
        return {
            "rms_deg": {"tilt_x": round(float(np.sqrt(np.mean(x * x))), 4), "tilt_y": round(float(np.sqrt(np.mean(y * y))), 4)},
            "max_abs_deg": {"tilt_x": round(float(np.abs(x).max()), 4), "tilt_y": round(float(np.abs(y).max()), 4)},
            "median_abs_deg": {"tilt_x": round(float(np.median(np.abs(x))), 4), "tilt_y": round(float(np.median(np.abs(y))), 4)},
            "count": len(self.ex),
        }


class Clock:
    """CPU time of this process (one OpenCV thread: the frame's CPU) and wall time, ms."""

    def __init__(self):
        self.cpu, self.wall = [], []

    def __enter__(self):
        self._c, self._w = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.cpu.append((time.process_time() - self._c) * 1e3)
        self.wall.append((time.perf_counter() - self._w) * 1e3)


def one_thread():
    cv2.setNumThreads(1)
    cv2.setUseOptimized(True)


def emit(obj):
    print(json.dumps(obj, indent=1))
