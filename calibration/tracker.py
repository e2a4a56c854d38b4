"""Camera-marker tracking: intrinsic calibration from chessboard views, the pose of the bending
plane from a board laid in it, sub-pixel marker centroids, and their positions in the plane.

Data side only: this module sees images (and the printed target's specification), never how
they were made (it does not import experiments.lab).

Conventions (SI units, metres; pixels [px] in the OpenCV convention, the centre of pixel
(col, row) at (u, v) = (col, row), images (H, W) uint8 grayscale):
- model frame: x along the body from the clamped base, z the bending direction, y the width;
  the markers lie in the plane y = 0. Plane positions are returned as (x, z) [m].
- pose: X_cam = R X_model + t (the model frame in the camera).
- markers: bright round blobs on a darker body and background.
- chessboard: `board` = inner corners (columns, rows); inner corner (i, j) at (i, j) * square_m
  in the board frame (z = 0, z pointing away from the printed face); the square diagonally
  outside corner (0, 0) is black, the one outside the last corner white — that is how the
  board's 180-degree ambiguity is resolved (it needs an odd x even board, e.g. 9 x 6).

Accuracy on the synthetic lab's images (its two cameras, 4 seeds x 7 bends of 11 markers + base,
a fresh calibration each): centroids within 0.10 px (strip) / 0.16 px (finger) of the true
projections, rms 0.03 / 0.06 px; plane positions within 0.04 mm, rms 0.011 / 0.015 mm
(tests/test_tracker.py asserts 0.5 px and 0.2 mm). The largest centroid errors are at the ends
of the body, where the dark body on one side only pulls the blurred fringe.

Perspective bias: the centroid of a projected disc is not the projection of its centre
(perspective and distortion make the image of a circle an off-centre oval). For 1.5 mm markers
in the plane 250-280 mm away, over the whole reach of the bodies (the lab cameras, the exact
outline's area centroid against the projected centre), it is at most 0.004 px (strip) /
0.006 px (finger), ~1.5 um in the plane: far below the tracker's own ~0.05 px, not corrected.
"""
from __future__ import annotations

import math
import multiprocessing
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

# undistortion to convergence: OpenCV's default of 5 fixed iterations leaves ~1e-3 px near the
# corners of a lens with k1 ~ -0.2 (its EPS is a reprojection error in px)
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
_SUBPIX = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-4)
_BOARD_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """Intrinsics and (once known) the pose of the marker plane.

    K (3, 3) [px]; dist (5,) (k1, k2, p1, p2, k3), OpenCV model; rms_px: RMS reprojection error
    of the intrinsic calibration; image_size (width, height) [px]; n_views: boards used;
    R (3, 3), t (3,) [m]: pose of the model frame in the camera (None until plane_pose);
    plane_rms_px: RMS reprojection error of the in-plane board."""
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    image_size: tuple[int, int]
    n_views: int
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    plane_rms_px: float | None = None

    def to_dict(self) -> dict:
        """JSON-able dict (lists and floats)."""
        d = {"K": self.K.tolist(), "dist": self.dist.tolist(), "rms_px": float(self.rms_px),
             "image_size": list(self.image_size), "n_views": int(self.n_views)}
        if self.R is not None:
            d.update(R=self.R.tolist(), t=self.t.tolist(), plane_rms_px=float(self.plane_rms_px))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CameraCalibration":
        """Inverse of to_dict."""
        has_plane = d.get("R") is not None
        return cls(K=np.asarray(d["K"], float), dist=np.asarray(d["dist"], float), rms_px=float(d["rms_px"]),
                   image_size=tuple(int(v) for v in d["image_size"]), n_views=int(d["n_views"]),
                   R=np.asarray(d["R"], float) if has_plane else None,
                   t=np.asarray(d["t"], float) if has_plane else None,
                   plane_rms_px=float(d["plane_rms_px"]) if has_plane else None)


def board_points(board=(9, 6), square_m: float = 0.010) -> np.ndarray:
    """Inner corners (board[0] * board[1], 3) [m] in the board frame, in OpenCV's detection order
    (row by row: corner (i, j) at index j * board[0] + i)."""
    i, j = np.meshgrid(np.arange(board[0]), np.arange(board[1]))
    return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], 1) * square_m


def find_corners(image: np.ndarray, board=(9, 6)) -> np.ndarray | None:
    """Sub-pixel inner corners (n, 2) [px] of a chessboard, in OpenCV's order, or None if absent."""
    found, corners = cv2.findChessboardCorners(image, board, flags=_BOARD_FLAGS)
    if not found:
        return None
    # the refinement window must stay inside one square: half the smallest corner spacing
    c = corners.reshape(-1, 2)
    spacing = np.linalg.norm(np.diff(c.reshape(board[1], board[0], 2), axis=1), axis=2).min()
    half = int(max(2, min(7, spacing // 2 - 1)))
    cv2.cornerSubPix(image, corners, (half, half), (-1, -1), _SUBPIX)
    return corners.reshape(-1, 2).astype(np.float64)


def calibrate_camera(images, board=(9, 6), square_m: float = 0.010, min_views: int | None = None,
                     flags: int = 0) -> CameraCalibration:
    """Intrinsic calibration (K, 5 distortion coefficients) from chessboard views.

    images: sequence of (H, W) uint8; board: inner corners (columns, rows); square_m [m].
    Views where the board is not found are skipped, but if fewer than min_views (default: 3/4 of
    the images, at least 3) remain, ValueError names the failed image indices. flags: passed to
    cv2.calibrateCamera (e.g. cv2.CALIB_FIX_K3: k3 is weakly determined when the boards do not
    reach the image corners, and a free k3 then extrapolates badly out there; inside the area the
    boards covered, both fit to a few hundredths of a pixel)."""
    images = list(images)
    if not images:
        raise ValueError("calibrate_camera: no images")
    min_views = max(3, math.ceil(0.75 * len(images))) if min_views is None else min_views
    found, missing = [], []
    for k, im in enumerate(images):
        c = find_corners(im, board)
        if c is None:
            missing.append(k)
        else:
            found.append(c)
    if len(found) < min_views:
        raise ValueError(f"chessboard {board} not found in images {missing} of {len(images)}: "
                         f"{len(found)} usable views, need at least {min_views}")
    h, w = images[0].shape[:2]
    obj = board_points(board, square_m).astype(np.float32)
    rms, K, dist, _, _ = cv2.calibrateCamera([obj] * len(found), [c.astype(np.float32) for c in found],
                                             (w, h), None, None, flags=flags)
    return CameraCalibration(K=K, dist=dist.ravel()[:5], rms_px=float(rms), image_size=(w, h), n_views=len(found))


def _grid_orderings(board) -> list[np.ndarray]:
    """Index permutations for the four ways a detector may walk a board's corner grid: as is,
    rows reversed, columns reversed, both (= 180 degrees)."""
    idx = np.arange(board[0] * board[1]).reshape(board[1], board[0])
    return [idx.ravel(), idx[:, ::-1].ravel(), idx[::-1, :].ravel(), idx[::-1, ::-1].ravel()]


def plane_pose(calib: CameraCalibration, image: np.ndarray, board=(9, 6), square_m: float = 0.010,
               origin_m=(0.0, 0.0, 0.0), axes=((1.0, 0.0, 0.0), (0.0, 0.0, -1.0)), corners=None,
               ) -> CameraCalibration:
    """Pose of the model frame from a view of the board lying in the bending plane.

    origin_m (3,) [m]: model position of inner corner (0, 0); axes (2, 3): model directions of the
    board's x axis (along its rows of board[0] corners) and y axis (along the board[1] columns).
    corners (n, 2) [px]: the board's inner corners if already detected (else found here).
    A detector may walk the grid in any of four orders (OpenCV 5 already starts at the black
    corner, older versions need not); the right one is the one that puts the camera in front of
    the printed face (board z < 0 at the camera) and the black outer square at corner (0, 0).
    Returns calib with R, t (X_cam = R X_model + t) and plane_rms_px.
    Raises ValueError if the board is not found or its orientation cannot be told."""
    ax = np.asarray(axes, float)
    if not (np.allclose(ax @ ax.T, np.eye(2), atol=1e-9)):
        raise ValueError(f"axes must be two orthonormal model directions, got {ax.tolist()}")
    corners = find_corners(image, board) if corners is None else np.asarray(corners, float).reshape(-1, 2)
    if corners is None:
        raise ValueError(f"plane_pose: chessboard {board} not found in the plane view")
    obj = board_points(board, square_m)
    # a dark/light probe at the centre of the outer square next to corner (0, 0)
    probe = np.array([[-0.5, -0.5, 0.0]]) * square_m
    smooth = cv2.GaussianBlur(image, (0, 0), 1.0)
    candidates = []  # (probe level [DN], rvec, tvec, relabelled corners)
    for order in _grid_orderings(board):
        img_pts = corners[order]  # entry k is the candidate's corner k
        ok, rvec, tvec = cv2.solvePnP(obj, img_pts, calib.K, calib.dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or (-cv2.Rodrigues(rvec)[0].T @ tvec.ravel())[2] >= 0:
            continue  # camera behind the printed face: a mirrored walk of the grid
        col, row = np.rint(cv2.projectPoints(probe, rvec, tvec, calib.K, calib.dist)[0].reshape(2)).astype(int)
        if 0 <= row < image.shape[0] and 0 <= col < image.shape[1]:
            candidates.append((float(smooth[row, col]), rvec, tvec, img_pts))
    candidates.sort(key=lambda c: c[0])
    # the two front-facing walks differ by 180 degrees: one probes the black square, one the white
    if len(candidates) < 2 or candidates[0][0] > 0.5 * candidates[1][0]:
        raise ValueError("plane_pose: cannot tell the board's orientation (need a visible black outer "
                         "square at corner (0, 0) and a white one at the last corner)")
    _, rvec, tvec, img_pts = candidates[0]
    rep = cv2.projectPoints(obj, rvec, tvec, calib.K, calib.dist)[0].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((rep - img_pts) ** 2, 1))))
    A = np.stack([ax[0], ax[1], np.cross(ax[0], ax[1])], 1)  # board -> model directions
    Rb = cv2.Rodrigues(rvec)[0]
    # X_cam = R_b X_board + t_b and X_board = A^T (X_model - o)  =>  R = R_b A^T, t = t_b - R o
    R = Rb @ A.T
    t = tvec.ravel() - R @ np.asarray(origin_m, float)
    return replace(calib, R=R, t=t, plane_rms_px=rms)


def detect_markers(image: np.ndarray, n_expected: int, axis_px=(1.0, 0.0), min_area_px: int = 5) -> np.ndarray:
    """Sub-pixel centroids (n_expected, 2) [px] of bright round markers, ordered along the body.

    Detection: a global threshold at 35 % of the way from the background (image median) to the
    brightest blob (peak of a 1 px blurred copy), connected components of at least min_area_px
    pixels. Centroid: per blob, the intensity-weighted mean of the pixels brighter than half its
    own local contrast (local background: median of a ring round the blob), weights I - that level:
    the blurred fringe and the light gradient then barely shift it, and the dark body is cut off.
    Order: by increasing projection of the centroid on axis_px, the image direction of the body
    axis (default left to right: the rig mounts the camera with model +x to the right); for a
    calibrated camera track_frames orders by model x instead.
    Raises ValueError naming both counts if the number of blobs found is not n_expected."""
    img = image.astype(np.float32)
    smooth = cv2.GaussianBlur(img, (0, 0), 1.0)
    bg, peak = float(np.median(smooth)), float(smooth.max())
    mask = (smooth > bg + 0.35 * (peak - bg)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    blobs = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= min_area_px]
    if len(blobs) != n_expected:
        raise ValueError(f"detect_markers: found {len(blobs)} markers, expected {n_expected}")
    h, w = img.shape
    pad = 4  # px: covers the blur fringe (sigma ~1 px) beyond the thresholded core
    cents = []
    for k in blobs:
        x0, y0, bw, bh = stats[k, :4]
        u0, v0 = max(x0 - 2 * pad, 0), max(y0 - 2 * pad, 0)
        u1, v1 = min(x0 + bw + 2 * pad, w), min(y0 + bh + 2 * pad, h)
        own = (labels[v0:v1, u0:u1] == k).astype(np.uint8)
        near = cv2.dilate(own, np.ones((2 * pad + 1, 2 * pad + 1), np.uint8)).astype(bool)
        ring = cv2.dilate(own, np.ones((4 * pad + 1, 4 * pad + 1), np.uint8)).astype(bool) & ~near
        win = img[v0:v1, u0:u1]
        local_bg = float(np.median(win[ring])) if ring.any() else bg
        level = local_bg + 0.5 * (float(smooth[v0:v1, u0:u1][own.astype(bool)].max()) - local_bg)
        wgt = np.where(near, np.maximum(win - level, 0.0), 0.0)
        vv, uu = np.mgrid[v0:v1, u0:u1]
        cents.append([(wgt * uu).sum() / wgt.sum(), (wgt * vv).sum() / wgt.sum()])
    cents = np.array(cents)
    return cents[np.argsort(cents @ np.asarray(axis_px, float))]


def pixels_to_plane(calib: CameraCalibration, px) -> np.ndarray:
    """Image points (..., 2) [px] -> model-frame (x, z) (..., 2) [m] on the plane y = 0: undistort
    to a ray, cut it with the plane (needs calib.R, calib.t from plane_pose)."""
    if calib.R is None:
        raise ValueError("pixels_to_plane: the calibration has no plane pose (run plane_pose first)")
    p = np.asarray(px, float)
    xy = cv2.undistortPoints(p.reshape(-1, 1, 2), calib.K, calib.dist, criteria=_UNDISTORT).reshape(-1, 2)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ calib.R  # ray directions in the model frame
    c = -calib.R.T @ calib.t  # camera centre in the model frame
    lam = -c[1] / d[:, 1]
    hit = c + lam[:, None] * d
    return hit[:, [0, 2]].reshape(p.shape[:-1] + (2,))


def track_frames(frames, calib: CameraCalibration, n_markers: int) -> np.ndarray:
    """Marker positions (n_frames, n_markers, 2) [m] (model x, z) from frames (each (H, W) uint8),
    every frame ordered by increasing model x (the base marker first, if in view and counted in
    n_markers). Raises ValueError naming the frame if a frame's marker count is off."""
    out = []
    for k, im in enumerate(frames):
        try:
            xz = pixels_to_plane(calib, detect_markers(im, n_markers))
        except ValueError as e:
            raise ValueError(f"frame {k}: {e}") from e
        out.append(xz[np.argsort(xz[:, 0])])
    return np.array(out).reshape(-1, n_markers, 2)


# ------------------------------------------------------------------------------ a live camera


class CameraFrame(NamedTuple):
    """One captured frame: index (from 0), t_host_s (host monotonic clock at capture [s]),
    t_source_s (the source's own position [s]: a file's frame time, a driver's timestamp; NaN if
    it gives none), image (H, W) uint8 grayscale."""

    index: int
    t_host_s: float
    t_source_s: float
    image: np.ndarray


def open_camera(source) -> cv2.VideoCapture:
    """An OpenCV VideoCapture of `source`: a device index (int, or a string of digits), a video
    file, or an image sequence given as a printf pattern ("clip/frame_%02d.png", read by OpenCV's
    image-sequence backend: lossless, as the marker centroids need). ValueError naming the source
    and why when it does not open or yields no frame."""
    spec = int(source) if isinstance(source, int) or str(source).isdigit() else str(source)
    if isinstance(spec, str) and "%" not in spec and not Path(spec).exists():
        raise ValueError(f"camera source {spec!r}: no such file (a device is an index, an image sequence a "
                         f"pattern such as frame_%02d.png)")
    cap = cv2.VideoCapture(spec)
    if not cap.isOpened():
        raise ValueError(f"camera source {spec!r}: OpenCV cannot open it (no such device, or an unsupported codec)")
    return cap


def camera_frames(source, rate_hz: float | None = None, loop: bool = False, stop=None):
    """Frames of `source` (see `open_camera`) as CameraFrame, grayscale. rate_hz: pace a file to
    this frame rate on the host clock (a device paces itself: None); loop: restart a file at its
    end (a bench's endless camera); stop: an Event that ends the stream. Each frame's t_host_s is
    taken when its grab returns (the capture time as the host sees it)."""
    cap = open_camera(source)
    period = 1.0 / rate_hz if rate_hz else 0.0
    t_next, index = time.monotonic(), 0
    try:
        while stop is None or not stop.is_set():
            if period:
                wait = t_next - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                t_next = max(t_next, time.monotonic()) + period  # late: no burst to catch up, as a camera
            if not cap.grab():
                if loop and index > 0:
                    cap.release()
                    cap = open_camera(source)
                    continue
                return
            t_host = time.monotonic()
            t_src = cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3
            ok, im = cap.retrieve()
            if not ok:
                return
            if im.ndim == 3:
                im = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)
            yield CameraFrame(index, t_host, t_src if np.isfinite(t_src) else float("nan"), im)
            index += 1
    finally:
        cap.release()


def track_frame(image: np.ndarray, calib: CameraCalibration, n_markers: int):
    """One frame's markers: (markers_px (n_markers, 2) [px], base_px (2,) [px], markers_xz
    (n_markers, 2) [m]), the base marker being the blob nearest the clamp (smallest model x) and
    the body's markers ordered along x, as the dataset's camera stream stores them. ValueError if
    the frame does not hold n_markers + 1 markers."""
    px = detect_markers(image, n_markers + 1)
    xz = pixels_to_plane(calib, px)
    order = np.argsort(xz[:, 0])
    px, xz = px[order], xz[order]
    return px[1:], px[0], xz[1:]


class _StopOrOrphaned:
    """Set when `stop` (an Event, or None) is, or when this process' parent (multiprocessing's;
    none: the main process) is no longer alive."""

    def __init__(self, stop):
        self.stop, self.parent = stop, multiprocessing.parent_process()

    def is_set(self) -> bool:
        return (self.stop is not None and self.stop.is_set()) or (self.parent is not None and not self.parent.is_alive())


def track_stream(source, calib: CameraCalibration, n_markers: int, rate_hz: float | None, out, stop,
                 loop: bool = True) -> None:
    """Track every frame of `source` (see `camera_frames`) and put on the queue `out`, per frame,
    ("frame", t_host_s, markers_px, base_px) or ("failed", t_host_s, message); ("error", message)
    if the source cannot be opened; ("end",) when it ends or `stop` (an Event) is set. Meant to run
    in a process of its own (`multiprocessing`, spawned): tracking holds the interpreter lock for
    milliseconds a frame, which an estimator in the same process would wait for. It also ends
    when the process that started it is gone: a looping source would otherwise track on for
    ever, an orphan, once its parent exits without setting `stop` (one did, for 50 min after a
    test run)."""
    try:
        for f in camera_frames(source, rate_hz, loop=loop, stop=_StopOrOrphaned(stop)):
            try:
                px, base, _ = track_frame(f.image, calib, n_markers)
            except ValueError as e:
                out.put(("failed", f.t_host_s, str(e)))
                continue
            out.put(("frame", f.t_host_s, px, base))
    except ValueError as e:
        out.put(("error", str(e)))
    out.put(("end",))
