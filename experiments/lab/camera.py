"""The synthetic lab's camera: a pinhole camera with lens distortion that films the markers on
the side of the strip or the finger, and the chessboard target used to calibrate it.

This is the *truth* side of the twin. `calibration/` never imports it: the tracker there only
sees the images rendered here and has to recover intrinsics, plane pose and marker positions
on its own.

Frames and units (SI, metres; pixels [px] in the OpenCV convention, the centre of pixel
(col, row) at (u, v) = (col, row)):
- model frame: x along the body from the clamped base (x = 0), z the bending direction, y the
  width; the markers lie in the bending plane y = 0, the base reference marker at (0, 0, 0);
- camera frame: X_cam = R X_model + t with R = Rodrigues(rvec), t = tvec (OpenCV); the camera
  sits on the -y side looking along +y, image right ~ model +x, image up ~ model +z.

Images are 8-bit grayscale, `size` = (width, height) px, shape (height, width). Markers are
*bright* (white stickers, albedo 0.95) on a dark body (0.22) over a darker textured background
(~0.10); the chessboard is black (0.06) / white (0.85) squares with a one-square white border.
Rendering is by inverse mapping: every (super)sample of every pixel is undistorted to a ray and
intersected with the marker plane or the board, so perspective and distortion shape the marker
outlines and board edges exactly. Then, in this order: illumination (a linear light gradient and
vignetting), Gaussian optical blur, shot and read noise, rounding to uint8.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.interpolate import CubicSpline

BASE_MARKER_M = np.zeros(3)  # the base reference marker, at the model origin [m]
BOARD = (9, 6)  # inner corners (columns, rows) of the calibration chessboard
BOARD_SQUARE_M = 0.010  # square side [m]: 10 x 7 squares = 100 x 70 mm, plus a 10 mm white border

# Body outline per rig for render_markers(body_band_m=...): offsets [m] of the side face's lower
# and upper edge from the marker line, along the in-plane normal (+z when straight). The strip's
# markers sit at mid-thickness of its 2 mm side; the finger's at 1.5 mm above its bottom face,
# the side face 24 mm tall (fem_jax/devices.py), the bellows' 30 mm (its chambers' tops drawn as one band).
BODY_BAND_M = {"strip": (-1.0e-3, 1.0e-3), "finger": (-1.5e-3, 22.5e-3), "finger_bellows": (-1.5e-3, 28.5e-3)}

_ALBEDO_MARKER, _ALBEDO_BODY = 0.95, 0.22
_ALBEDO_BLACK, _ALBEDO_WHITE = 0.06, 0.85
_N_BOARD = 9  # samples per pixel for the board (whole image; the rays are cached, ~22 MB)
_N_MARKER = 36  # samples per pixel for the markers (small patches only)
# undistortion to convergence: the default 5 fixed iterations leave ~1e-3 px at the corners
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)


@dataclass(frozen=True)
class CameraTruth:
    """The true camera of a rig (all fields tuples/floats so it is hashable: rays are cached).

    size: (width, height) [px]; fx, fy, cx, cy [px]; dist: (k1, k2, p1, p2, k3) OpenCV model;
    rvec [rad], tvec [m]: pose of the model frame in the camera (X_cam = R X_model + t);
    pixel_noise_px: std of a marker tracker's position noise (observe, 30 Hz);
    marker_radius_m: physical marker radius; blur_sigma_px: Gaussian optical blur;
    light_gradient: the light falls linearly by this fraction from the top-left to the bottom-right
    corner; vignetting: relative fall-off at the image corners (quadratic in radius);
    read_noise_dn, shot_noise: sensor noise, std = sqrt(read^2 + shot * signal) [8-bit DN]."""
    size: tuple[int, int] = (640, 480)
    fx: float = 950.0
    fy: float = 951.0
    cx: float = 322.5
    cy: float = 238.0
    dist: tuple[float, float, float, float, float] = (-0.17, 0.09, 3e-4, -2e-4, -0.01)
    rvec: tuple[float, float, float] = (1.5708, 0.0, 0.0)
    tvec: tuple[float, float, float] = (-0.06, 0.0, 0.28)
    pixel_noise_px: float = 0.15
    marker_radius_m: float = 1.5e-3
    blur_sigma_px: float = 0.8
    light_gradient: float = 0.3
    vignetting: float = 0.2
    read_noise_dn: float = 1.5
    shot_noise: float = 0.03

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix [px]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def R(self) -> np.ndarray:
        """(3, 3) rotation model -> camera."""
        return cv2.Rodrigues(np.asarray(self.rvec, float))[0]


def _mount(view_centre_m, distance_m, tilt_rad) -> tuple[tuple, tuple]:
    """(rvec, tvec) of a camera on the -y side at `distance_m` from `view_centre_m` (model
    point, m), image right = +x, image up = +z, then rotated by the small mounting error
    `tilt_rad` (rotation vector in the camera frame)."""
    R0 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # x_cam = x, y_cam = -z, z_cam = y
    R = cv2.Rodrigues(np.asarray(tilt_rad, float))[0] @ R0
    t = np.array([0.0, 0.0, distance_m]) - R @ np.asarray(view_centre_m, float)
    return tuple(cv2.Rodrigues(R)[0].ravel().tolist()), tuple(t.tolist())


def default_camera(rig: str) -> CameraTruth:
    """The camera of the strip or the finger rig (640 x 480, barrel distortion).

    strip: body 0..120 mm, bending +-50 mm. 280 mm away, fx = 950 px (a ~37 deg horizontal
      field): the view at the body is ~190 x 140 mm, i.e. >= 34 mm margin along x and ~20 mm
      beyond +-50 mm in z; 3.4 px/mm, a 1.5 mm marker ~5 px in radius. k1 = -0.17 (about
      -2.7 %, 11 px, at the corners).
    finger: body 0..85 mm, bending +-40 mm (it curls towards -z). 250 mm away, fx = 1000 px
      (~36 deg): view ~160 x 120 mm, ~37 mm margin along x, ~20 mm beyond +-40 mm; 4 px/mm, markers ~6 px
      in radius. k1 = -0.21 (about -3 %, 12 px, at the corners).
    Both are mounted with a 1-2 deg error (the tracker must not assume a square-on view) and
    an off-centre principal point."""
    if rig not in CAMERAS:
        raise ValueError(f"rig must be one of {tuple(CAMERAS)}, got {rig!r}")
    aim, distance, tilt, intrinsics = CAMERAS[rig]
    rvec, tvec = _mount(aim, distance, tilt)
    return CameraTruth(**intrinsics, rvec=rvec, tvec=tvec)


# per rig (default_camera's docstring): the point aimed at [m], the distance [m], the mounting
# error, and the intrinsics (fx, fy, cx, cy [px], distortion k1 k2 p1 p2 k3)
CAMERAS = {
    "strip": ((0.060, 0.0, 0.0), 0.280, (0.02, -0.03, 0.015),
              dict(fx=950.0, fy=951.0, cx=322.5, cy=238.0, dist=(-0.17, 0.09, 3e-4, -2e-4, -0.01))),
    "finger": ((0.0425, 0.0, 0.0), 0.250, (-0.025, 0.02, -0.01),
               dict(fx=1000.0, fy=999.0, cx=317.0, cy=243.5, dist=(-0.21, 0.12, -2e-4, 4e-4, -0.02))),
}


# ---------------------------------------------------------------------------- projection

def project(cam: CameraTruth, points) -> np.ndarray:
    """Pinhole projection with distortion, no noise: points (..., 3) [m, model frame] ->
    (..., 2) [px]."""
    p = np.asarray(points, float)
    uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.asarray(cam.rvec, float), np.asarray(cam.tvec, float),
                              cam.K, np.asarray(cam.dist, float))
    return uv.reshape(p.shape[:-1] + (2,))


def observe(cam: CameraTruth, points, rng: np.random.Generator) -> np.ndarray:
    """What a marker tracker delivers (per frame, 30 Hz): the projection (..., 2) [px] of points
    (..., 3) [m] plus isotropic Gaussian noise of std cam.pixel_noise_px."""
    uv = project(cam, points)
    return uv + rng.normal(0.0, cam.pixel_noise_px, uv.shape)


def _rays(cam: CameraTruth, uv: np.ndarray) -> np.ndarray:
    """Pixel positions (n, 2) [px] -> camera-frame rays (n, 3) with z = 1 (exact undistortion)."""
    xy = cv2.undistortPoints(np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2), cam.K,
                             np.asarray(cam.dist, float), criteria=_UNDISTORT).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], 1)


def _sample_grid(u0: int, v0: int, w: int, h: int, n: int) -> np.ndarray:
    """Sample positions (h, w, n, 2) [px] in the pixels [u0, u0+w) x [v0, v0+h): per pixel an
    'n-rooks' pattern (one sample in each of n columns and n rows of its n x n sub-grid, rows
    permuted and positions jittered per pixel, from a fixed seed). A regular ss x ss grid would
    quantise the coverage of an edge parallel to the pixel grid to 1/ss and bias edges and
    corners by up to 1/(2 ss) px; this pattern has n levels and no bias (jitter)."""
    rng = np.random.default_rng((u0, v0, w, h, n))
    cols = (np.arange(n) + rng.uniform(size=(h, w, n))) / n
    rows = (rng.permuted(np.broadcast_to(np.arange(n), (h, w, n)), axis=2) + rng.uniform(size=(h, w, n))) / n
    U = u0 + np.arange(w)[None, :, None] + cols - 0.5
    V = v0 + np.arange(h)[:, None, None] + rows - 0.5
    return np.stack([U, V], -1)


@functools.lru_cache(maxsize=2)
def _image_rays(cam: CameraTruth) -> tuple[np.ndarray, np.ndarray]:
    """Rays (x, y, 1) of the whole image's board samples: x, y each (H, W, _N_BOARD) float32."""
    w, h = cam.size
    grid = _sample_grid(0, 0, w, h, _N_BOARD)
    xy = _rays(cam, grid.reshape(-1, 2)).astype(np.float32)
    return xy[:, 0].reshape(grid.shape[:3]), xy[:, 1].reshape(grid.shape[:3])


# ---------------------------------------------------------------------------- image formation

def _background(cam: CameraTruth, rng: np.random.Generator) -> np.ndarray:
    """Albedo (H, W) of a dull textured backdrop: ~0.10 with smooth blotches and fine grain."""
    w, h = cam.size
    coarse = cv2.resize(rng.normal(0.0, 1.0, (8, 10)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 1.5)
    return np.clip(0.10 + 0.025 * coarse + 0.04 * fine, 0.02, 0.2)


def _illumination(cam: CameraTruth) -> np.ndarray:
    """Relative irradiance (H, W): a linear light gradient times quadratic vignetting, max 1."""
    w, h = cam.size
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = (0.8 * u / (w - 1) + 0.6 * v / (h - 1)) / 1.4
    r2 = ((u - cam.cx) ** 2 + (v - cam.cy) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    return (1.0 - cam.light_gradient * ramp) * (1.0 - cam.vignetting * r2)


def _expose(cam: CameraTruth, albedo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Scene albedo (H, W) in [0, 1] -> uint8 image: light, blur, sensor noise, quantisation."""
    signal = 255.0 * albedo * _illumination(cam)
    if cam.blur_sigma_px > 0:
        signal = cv2.GaussianBlur(signal.astype(np.float32), (0, 0), cam.blur_sigma_px)
    std = np.sqrt(cam.read_noise_dn ** 2 + cam.shot_noise * np.maximum(signal, 0.0))
    return np.clip(np.rint(signal + std * rng.standard_normal(signal.shape)), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- markers

def _paint_body(cam: CameraTruth, albedo: np.ndarray, points: np.ndarray, band: tuple[float, float]) -> None:
    """Paint the body's side face, in place: the band [band[0], band[1]] [m] off the marker line
    (a cubic spline through `points`, in their order) along its in-plane normal. Not measured by
    the tracker, so drawn as a projected polygon (cv2, anti-aliased) rather than ray-traced."""
    xz = points[:, [0, 2]]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xz, axis=0), axis=1))])
    line = CubicSpline(s, xz) if len(points) > 2 else (lambda q: xz[0] + np.outer(q / s[-1], xz[-1] - xz[0]))
    q = np.linspace(0.0, s[-1], max(int(s[-1] / 5e-4), 2))
    c = line(q)
    tan = np.gradient(c, axis=0)
    nrm = np.stack([-tan[:, 1], tan[:, 0]], 1) / np.linalg.norm(tan, axis=1)[:, None]
    outline = np.concatenate([c + band[0] * nrm, (c + band[1] * nrm)[::-1]])
    outline3 = np.stack([outline[:, 0], np.full(len(outline), points[:, 1].mean()), outline[:, 1]], 1)
    w, h = cam.size
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.rint(project(cam, outline3) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    cover = mask.astype(np.float32) / 255.0
    albedo *= 1.0 - cover
    albedo += cover * _ALBEDO_BODY


def _paint_marker(cam: CameraTruth, albedo: np.ndarray, centre: np.ndarray) -> None:
    """Paint one round marker (radius cam.marker_radius_m, in the plane y = centre[1]), in place,
    with its exact projected outline: each supersample's ray is cut with the marker's plane and
    kept if it falls inside the disc; the pixel gets the covered fraction."""
    R, t = cam.R, np.asarray(cam.tvec, float)
    uv = project(cam, centre)
    r_px = cam.marker_radius_m * max(cam.fx, cam.fy) / (R @ centre + t)[2]
    half = int(np.ceil(1.3 * r_px)) + 2  # distortion and tilt stretch the outline by a few %
    w, h = cam.size
    u0, v0 = max(int(np.floor(uv[0])) - half, 0), max(int(np.floor(uv[1])) - half, 0)
    u1, v1 = min(int(np.floor(uv[0])) + half + 1, w), min(int(np.floor(uv[1])) + half + 1, h)
    if u1 <= u0 or v1 <= v0:
        return  # outside the image
    grid = _sample_grid(u0, v0, u1 - u0, v1 - v0, _N_MARKER)
    d_model = _rays(cam, grid.reshape(-1, 2)) @ R  # ray directions in the model frame (R^T d)
    c_model = -R.T @ t  # camera centre in the model frame
    lam = (centre[1] - c_model[1]) / d_model[:, 1]
    hit = c_model + lam[:, None] * d_model
    inside = ((hit[:, 0] - centre[0]) ** 2 + (hit[:, 2] - centre[2]) ** 2 <= cam.marker_radius_m ** 2) & (lam > 0)
    cover = inside.reshape(grid.shape[:3]).mean(axis=2, dtype=np.float32)
    patch = albedo[v0:v1, u0:u1]
    patch *= 1.0 - cover
    patch += cover * _ALBEDO_MARKER


def render_markers(cam: CameraTruth, points, rng: np.random.Generator, body_band_m: tuple[float, float] | None = None,
                   background: np.ndarray | None = None) -> np.ndarray:
    """One camera frame (H, W) uint8 of bright round markers centred at `points` (n, 3) [m,
    model frame, normally y = 0; include BASE_MARKER_M yourself if it should be seen].

    body_band_m: if given (e.g. BODY_BAND_M["strip"]), the body's side face is painted behind the
    markers, as a band along the spline through the points (in the given order, base first).
    background: albedo (H, W) of the backdrop, to keep it fixed over a clip (else a fresh one)."""
    pts = np.atleast_2d(np.asarray(points, float))
    albedo = (_background(cam, rng) if background is None else background).astype(np.float32, copy=True)
    if body_band_m is not None and len(pts) > 1:
        _paint_body(cam, albedo, pts, body_band_m)
    for p in pts:
        _paint_marker(cam, albedo, p)
    return _expose(cam, albedo, rng)


def render_clip(cam: CameraTruth, marker_positions, rng: np.random.Generator, base: bool = True,
                body_band_m: tuple[float, float] | None = None) -> list[np.ndarray]:
    """Frames of a recording: marker_positions (n_frames, n_markers, 3) [m] -> n_frames images
    (H, W) uint8. base=True prepends the base reference marker BASE_MARKER_M to every frame (so
    the tracker then sees n_markers + 1 markers); the backdrop stays the same over the clip, the
    sensor noise is fresh per frame."""
    pos = np.asarray(marker_positions, float)
    background = _background(cam, rng)
    frames = []
    for p in pos:
        pts = np.concatenate([BASE_MARKER_M[None], p]) if base else p
        frames.append(render_markers(cam, pts, rng, body_band_m, background))
    return frames


# ---------------------------------------------------------------------------- chessboard target

def board_albedo(bx: np.ndarray, by: np.ndarray, board=BOARD, square_m: float = BOARD_SQUARE_M) -> np.ndarray:
    """Albedo of the printed target at board coordinates (bx, by) [m] (NaN off the paper).

    Inner corner (i, j) is at (i, j) * square_m, i < board[0], j < board[1]; the (board[0]+1) x
    (board[1]+1) squares start at -square_m, and square (a, b) (counted from there) is black when
    a + b is even: the square diagonally outside corner (0, 0) is black, the one outside the last
    corner white (so a 9 x 6 board's orientation can be told apart). A one-square white border."""
    nx, ny = board[0] + 1, board[1] + 1
    a, b = np.meshgrid(np.arange(-2, nx + 2), np.arange(-2, ny + 2), indexing="ij")  # square indices
    lut = np.where((a >= 0) & (a < nx) & (b >= 0) & (b < ny) & ((a + b) % 2 == 0), _ALBEDO_BLACK, _ALBEDO_WHITE)
    lut[(a < -1) | (a > nx) | (b < -1) | (b > ny)] = np.nan
    lut = lut.astype(np.float32)
    # a look-up by clipped index: one gather instead of a dozen whole-image comparisons
    ia = np.clip(np.asarray(bx) * np.float32(1 / square_m) + np.float32(3), 0, nx + 3).astype(np.int16)
    ib = np.clip(np.asarray(by) * np.float32(1 / square_m) + np.float32(3), 0, ny + 3).astype(np.int16)
    return lut[ia, ib]


def render_target(cam: CameraTruth, board_pose, rng: np.random.Generator, board=BOARD,
                  square_m: float = BOARD_SQUARE_M) -> np.ndarray:
    """A view (H, W) uint8 of the chessboard target at board_pose = (rvec, tvec): X_cam = R_b
    X_board + t_b [m], the board in its z = 0 plane. Inverse mapping: every supersample's ray
    (exact undistortion) is cut with the board plane, so the lens distortion is exact."""
    Rb = cv2.Rodrigues(np.asarray(board_pose[0], float))[0]
    tb = np.asarray(board_pose[1], float).ravel()
    x, y = _image_rays(cam)
    Rb32, tb32 = Rb.astype(np.float32), tb.astype(np.float32)  # float32 scalars keep float32 arrays
    n = Rb32[:, 2]
    lam = (n @ tb32) / (n[0] * x + n[1] * y + n[2])  # ray (x, y, 1) meets the board plane
    # board coordinates R_b^T (lam d - t_b), written out per component (the (N, 3) matmuls are slow)
    px, py, pz = lam * x - tb32[0], lam * y - tb32[1], lam - tb32[2]
    Rb = Rb32
    bx = Rb[0, 0] * px + Rb[1, 0] * py + Rb[2, 0] * pz
    by = Rb[0, 1] * px + Rb[1, 1] * py + Rb[2, 1] * pz
    albedo = board_albedo(bx, by, board, square_m)
    albedo = np.where(np.isnan(albedo) | (lam <= 0), _background(cam, rng)[..., None], albedo)
    return _expose(cam, albedo.mean(axis=2, dtype=np.float32), rng)


def _view_centre(cam: CameraTruth) -> np.ndarray:
    """Model point (3,) [m] where the principal ray meets the plane y = 0."""
    R, t = cam.R, np.asarray(cam.tvec, float)
    c, d = -R.T @ t, R.T @ np.array([0.0, 0.0, 1.0])
    return c - c[1] / d[1] * d


def _board_in_view(cam: CameraTruth, Rb: np.ndarray, tb: np.ndarray, board, square_m, margin_px=12.0) -> bool:
    """True if the whole paper (squares and border) lies in front of the camera and in the image."""
    lo, hix, hiy = -2 * square_m, (board[0] + 1) * square_m, (board[1] + 1) * square_m
    edge = np.linspace(0.0, 1.0, 9)
    pts = np.concatenate([np.stack([lo + (hix - lo) * edge, np.full(9, y), np.zeros(9)], 1) for y in (lo, hiy)]
                         + [np.stack([np.full(9, x), lo + (hiy - lo) * edge, np.zeros(9)], 1) for x in (lo, hix)])
    cam_pts = pts @ Rb.T + tb
    if np.any(cam_pts[:, 2] <= 0):
        return False
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(Rb)[0], tb, cam.K, np.asarray(cam.dist, float))
    uv = uv.reshape(-1, 2)
    w, h = cam.size
    return bool(np.all((uv > margin_px) & (uv < np.array([w, h]) - 1 - margin_px)))


def _fit_board(cam: CameraTruth, Rb, aim_px, dist, board, square_m) -> np.ndarray:
    """t_b (3,) [m] putting the board's centre on the ray through the principal point + aim_px at
    depth dist, slid towards the centre and then moved back (5 % steps) until the board fits."""
    centre = np.array([(board[0] - 1) / 2, (board[1] - 1) / 2, 0.0]) * square_m
    for grow in 1.05 ** np.arange(12):
        for shrink in np.linspace(1.0, 0.0, 21):
            ray = _rays(cam, (np.array([cam.cx, cam.cy]) + shrink * np.asarray(aim_px))[None])[0]
            tb = dist * grow * ray - Rb @ centre
            if _board_in_view(cam, Rb, tb, board, square_m):
                return tb
    raise ValueError(f"board {board} x {square_m} m does not fit the view up to {dist * grow:.3f} m")


def calibration_poses(cam: CameraTruth, rng: np.random.Generator, n_views: int = 8, board=BOARD,
                      square_m: float = BOARD_SQUARE_M) -> list[tuple[np.ndarray, np.ndarray]]:
    """n_views board poses (rvec, tvec) for calibration: tilted 25-35 deg about varied axes, rolled
    up to 15 deg, at 85-115 % of the working distance, pushed towards the image corners and
    edges as far as the whole board stays in view (so the distortion is sampled everywhere)."""
    depth = (cam.R @ _view_centre(cam) + np.asarray(cam.tvec, float))[2]
    w, h = cam.size
    aims = [(-1, -1), (1, 1), (1, -1), (-1, 1), (0, -1), (0, 1), (-1, 0), (1, 0)]
    poses = []
    for k in range(n_views):
        phi = 2 * np.pi * k / max(n_views, 1) + rng.uniform(-0.3, 0.3)
        tilt = np.deg2rad(rng.uniform(25, 35)) * np.array([np.cos(phi), np.sin(phi), 0.0])
        roll = np.array([0.0, 0.0, np.deg2rad(rng.uniform(-15, 15))])
        Rb = cv2.Rodrigues(tilt)[0] @ cv2.Rodrigues(roll)[0]
        aim = np.array(aims[k % len(aims)], float) * [w / 2, h / 2]
        tb = _fit_board(cam, Rb, aim, depth * rng.uniform(0.85, 1.15), board, square_m)
        poses.append((cv2.Rodrigues(Rb)[0].ravel(), tb))
    return poses


def calibration_views(cam: CameraTruth, rng: np.random.Generator, n_views: int = 8, board=BOARD,
                      square_m: float = BOARD_SQUARE_M) -> list[np.ndarray]:
    """Images (H, W) uint8 of the chessboard at the poses of calibration_poses."""
    return [render_target(cam, p, rng, board, square_m) for p in calibration_poses(cam, rng, n_views, board, square_m)]


PLANE_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # board x -> model +x, board y -> model -z


def plane_view(cam: CameraTruth, rng: np.random.Generator, board=BOARD, square_m: float = BOARD_SQUARE_M,
               origin_m=None, axes=PLANE_AXES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The board laid IN the bending plane y = 0 (printed face towards the camera), to give the
    tracker the plane's pose. Returns (image (H, W) uint8, origin_m (3,), axes (2, 3)): inner
    corner (0, 0) sits at the model point origin_m [m] and the board's x / y axes (along its rows
    of board[0] corners / columns of board[1] corners) point along the model directions axes[0] /
    axes[1] (default PLANE_AXES: +x / -z, the board's normal then +y, away from the camera; axes
    must keep the printed face towards -y). Default origin: the board centred on the view,
    rounded to 0.5 mm, as a lab would place and measure it."""
    ax = np.asarray(axes, float)
    A = np.stack([ax[0], ax[1], np.cross(ax[0], ax[1])], 1)  # board -> model directions
    if A[1, 2] <= 0:
        raise ValueError(f"axes {ax.tolist()} turn the printed face away from the camera (normal must be +y)")
    if origin_m is None:
        half = np.array([(board[0] - 1) / 2, (board[1] - 1) / 2, 0.0]) * square_m
        origin_m = np.round((_view_centre(cam) - A @ half) / 5e-4) * 5e-4
    origin_m = np.asarray(origin_m, float)
    R, t = cam.R, np.asarray(cam.tvec, float)
    pose = (cv2.Rodrigues(R @ A)[0].ravel(), R @ origin_m + t)  # X_cam = R (o + A X_board) + t
    return render_target(cam, pose, rng, board, square_m), origin_m, ax.copy()
