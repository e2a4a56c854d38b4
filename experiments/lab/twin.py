"""The mechanical twin of both rigs: a finer mesh, a Yeoh law and physics the estimator lacks.

The twin reuses fem_jax's solver (its Newton and elements are verified), but it is a different
model from the estimator's (the device files meshes/strip.toml, finger.toml, finger_bellows.toml),
on purpose. `model_form_differences` lists them per body, with the figures of the built twin and
the estimator's device file; the recorder writes that list into every truth.json, so a
diagnosis can be scored against it:

| | estimator | twin |
|---|---|---|
| mesh | the device file's (strip 1,188 / finger 4,887 / bellows 39,663 DOFs) | its own, finer, not nested (strip 8,505 / finger 15,354 graded to 1.5 mm at the walls / bellows 55,953 in 4 mm cells) |
| material | Neo-Hookean, nu = 0.45 | Yeoh (C20 = 0.2 C10 built in; more with the stiffening effect), nu = 0.45 |
| moduli | strip 30 MPa, finger 1.37 MPa (the paper's) | strip 40 MPa, finger 1.20 MPa (truth, in truth.json only) |
| contact | 2-3 mm pads at the estimator's points | 5 mm pads anywhere (a load between two grid pads is split linearly between them) |
| sensor line | tangent at 8 points | the sensor as a stiff strip: tangent of the deformed line smoothed over its bending length |
| constraint layer | penalty EA = 2e4 N | EA = 1e5 N (closer to the 3.2e5 N of a 0.2 x 8 mm steel strip) |
| gravity | off | always along the mount's vertical (-y, across the stiff width); tilted into the bending plane by the gravity effect |

Mechanical effects (off by default; magnitudes in the effect configuration, see config.py):
- viscoelastic body: a Prony series E(t) = E_inf (1 + sum_i g_i exp(-t/tau_i)) for the whole body
  (one relaxation function, constant Poisson ratio). By the elastic-viscoelastic correspondence
  principle the displacement under a load history is then the elastic (E_inf) solution under
  an *effective* load history L_eff(t) = E_inf * eps(t), eps the strain of a 1D generalised
  Maxwell element driven by the stress L(t); exact for linear elasticity, an approximation at
  large deflection (stated). `viscoelastic_loads` computes L_eff for every load channel.
- stiffening at large strain: the Yeoh coefficients C20/C10 and C30/C10 raised.
- gravity in the bending plane: the mount tilted by an angle about x.
- compliant base clamp: a rotational spring k [N m/rad] about the y axis at the base centre;
  the solved body is turned rigidly by theta = M_y / k, M_y the base moment of the support
  reactions (a first-order composition: the dead loads' lines of action are not re-turned).
- contact-location error: see protocols.py (the arm's pad shifted along the finger).
- chamber wall thickness (finger): side walls and roof (the bellows: end walls too) scaled by
  (1 + delta) -- a new mesh.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax.materials import lame
from fem_jax.mesh import embed_points, with_sets
from fem_jax.model import Model, Pad, build_model, external_forces, full_displacement, make_params
from fem_jax.solver import NewtonOptions, equilibrium

G = 9.81  # [m/s^2]


@dataclass(frozen=True)
class Yeoh:
    """Compressible Yeoh law (a fem_jax MaterialLaw):

        psi = C10 [(I1b - 3) + c2 (I1b - 3)^2 + c3 (I1b - 3)^3] + K/2 (ln J)^2,

    I1b = J^(-2/3) tr(F^T F), C10 = mu/2, K = lam + 2 mu/3 from (E, nu): at small strain it is
    Hooke's law with the same E and nu as the estimator's Neo-Hookean, so E is the twin's
    small-strain modulus. c2 = C20/C10, c3 = C30/C10 [-] set the stiffening at large strain
    (Yeoh fits of printed TPU and silicone elastomers give C20/C10 of order 0.01-1)."""

    c2: float = 0.2
    c3: float = 0.0

    def energy_density(self, F, E, nu):
        mu, lam = lame(E, nu)
        J = jnp.linalg.det(F)
        x = J ** (-2.0 / 3.0) * jnp.sum(F * F) - 3.0
        return 0.5 * mu * (x + self.c2 * x ** 2 + self.c3 * x ** 3) + 0.5 * (lam + 2.0 * mu / 3.0) * jnp.log(J) ** 2


@dataclass(frozen=True)
class TwinTruth:
    """The twin's ground-truth mechanics (written to truth.json; nothing in calibration/ reads it).

    E: small-strain Young's modulus [Pa] (the long-term modulus E_inf when viscoelastic);
    nu [-]; density [kg/m^3]; c2, c3: Yeoh ratios [-]; pad_radius [m]; layer_EA [N];
    gravity_tilt_deg: mount tilt putting g sin(tilt) into the bending plane (-z) [deg];
    clamp_k: base rotational stiffness [N m/rad] (inf = rigid); wall_scale: finger wall
    thickness factor [-] (DESIGNS: which walls); prony: ((g_i, tau_i [s]), ...) relaxation
    terms; body: the design on the rig (BODIES; "" = the rig's first)."""

    rig: str
    E: float
    nu: float = 0.45
    density: float = 1100.0
    c2: float = 0.2
    c3: float = 0.0
    pad_radius: float = 0.005
    layer_EA: float = 1e5
    gravity_tilt_deg: float = 0.0
    clamp_k: float = float("inf")
    wall_scale: float = 1.0
    prony: tuple = ()
    body: str = ""

    def __post_init__(self):
        if not self.body:
            object.__setattr__(self, "body", BODIES[self.rig][0])
        if self.body not in BODIES[self.rig]:
            raise ValueError(f"body {self.body!r} is not a body of the {self.rig} rig; it has {BODIES[self.rig]}")


TRUTH_DEFAULTS = {"strip": dict(E=40e6, density=1200.0), "finger": dict(E=1.20e6, density=1100.0)}
# each rig's bodies, by the id of the shipped device the estimator uses for it (the first is
# the rig's default: the bellows finger, whose bundle datasets/ holds; the box finger stays
# recordable for comparison)
BODIES = {"strip": ("strip",), "finger": ("finger_bellows", "finger")}
# the twin's own mesh per body: finer than the estimator's (meshes/*.toml), not nested in it --
# the bellows' 4 mm cells (55,953 DOFs) against the estimator's 5 mm (39,663): 3.5 mm (88,959)
# costs 7 s a keyframe against 3.9 s, which would put the finger bundle at ~3.5 h instead of
# ~2 h on 2 cores (its distance to a converged answer: CHANGELOG.md)
TWIN_MAX_CELL = {"strip": (0.003, 0.005, 0.000667), "finger": (0.010, 0.009, 0.0105),
                 "finger_bellows": (0.004, 0.004, 0.004)}
TWIN_MIN_CELL = {"strip": None, "finger": 0.0015, "finger_bellows": None}
PAD_STEP = 0.0025  # [m] spacing of the twin's load-point grid
PAD_X0 = 0.010  # [m] first grid point
PAD_END_MARGIN = 0.0025  # [m] the finger's last grid point lies this far from its tip
SENSOR_TAPS = np.linspace(0.0, 0.080, 9)  # [m] tap positions along the sensor: 8 segments of 10 mm
# [m] bending length over which the sensor (and, in the finger, the steel layer it is glued to)
# smooths the body's surface line: a beam of bending stiffness EI on a foundation of modulus k
# follows only wavelengths above (4 EI / k)^(1/4): 0.2 x 8 mm steel (EI = 1.1e-3 N m^2) on the
# 3 mm elastomer base (k ~ E b / t = 3.2e6 Pa) gives 6 mm; the bellows' base (15.5 mm) is deeper
# than that wavelength, so the foundation's depth is the wavelength itself, k ~ E b / L:
# L^3 = 4 EI / (E b) gives 7.7 mm; the strip's bare sensor in its slit ~2 mm
SENSOR_SMOOTHING = {"strip": 0.002, "finger": 0.006, "finger_bellows": 0.0077}


@dataclass(frozen=True)
class Twin:
    """A built twin: the FEM model, its load-point grid and its sensor/marker geometry.

    pad_x (n_pads,) [m] grid positions along x (pads in Params.forces order); taps (9, 3) [m]
    sensor tap points; markers (n_markers, 3) [m] nominal marker points; base (3,) [m] the
    clamp's centre (pivot of the compliant clamp and the camera's base reference)."""

    truth: TwinTruth
    model: Model
    pad_x: np.ndarray
    taps: np.ndarray
    markers: np.ndarray
    base: np.ndarray


def _finger_design(g, walls: tuple):
    """(truth, dir) -> .toml of the finger design g whose wall fields `walls` the wall-thickness
    effect scales (a different body: its own files, never the shipped ones)."""
    def write(truth: TwinTruth, directory: Path) -> Path:
        scaled = replace(g, **{w: getattr(g, w) * truth.wall_scale for w in walls}) if truth.wall_scale != 1.0 else g
        return pm.write_finger_device(scaled, directory, f"{truth.body}_twin_walls_{truth.wall_scale:.4f}")
    return write


# each body's parametric design written as a device file (body -> (truth, dir) -> .toml); the
# bellows' walls that unfold (end walls), its side walls and roofs all scale with the effect
DESIGNS = {"strip": lambda truth, d: pm.write_strip_device(pm.StripGeometry(), d, "strip_twin"),
           "finger": _finger_design(pm.FingerGeometry(), ("side_wall", "roof")),
           "finger_bellows": _finger_design(pm.BellowsFingerGeometry(), ("end_wall", "side_wall", "roof"))}
# [m] how far the load-point grid stops short of the tip: the strip's pad fits on the body, the
# finger's arm stops PAD_END_MARGIN short of its end wall
PAD_END = {"strip": lambda truth: truth.pad_radius, "finger": lambda truth: PAD_END_MARGIN}


def _body_dir(stl_dir: Path | None) -> Path:
    """Where the twin writes its body's surface and device file (from the parametric design,
    never the shipped files): stl_dir, or a fresh temporary directory."""
    if stl_dir is None:
        import tempfile
        return Path(tempfile.mkdtemp(prefix="fem_jax_twin_"))
    Path(stl_dir).mkdir(parents=True, exist_ok=True)
    return Path(stl_dir)


def build_twin(truth: TwinTruth, stl_dir: Path | None = None) -> Twin:
    """Mesh and assemble the twin of truth.body (on the rig truth.rig) from its parametric design
    (fem_jax.parametric), on the twin's own finer mesh; stl_dir: where its body files go."""
    rig, body = truth.rig, truth.body
    dev = dv.load(DESIGNS[body](truth, _body_dir(stl_dir)))
    mesh = dv.device_mesh(dev, max_cell=TWIN_MAX_CELL[body], min_cell=TWIN_MIN_CELL[body], grade_at=None)
    # the load-point grid on the face the device's pads sit on, pushing as they do; the taps
    # along its sensor line; the base point at the markers' height at the clamp
    face = dev.pads[0]
    length = float(np.max(mesh.nodes[:, 0]))
    pad_x = np.arange(PAD_X0, length - PAD_END[rig](truth) + 1e-9, PAD_STEP)
    pads = tuple(Pad(f"p{k}", (x, face.centre[1], face.centre[2]), face.normal, truth.pad_radius)
                 for k, x in enumerate(pad_x))
    sensor = dev.point_sets[dev.readout["set"]]
    taps = np.stack([SENSOR_TAPS, np.full(9, sensor[0, 1]), np.full(9, sensor[0, 2])], 1)
    base = np.array([0.0, 0.0, dev.point_sets["markers"][0, 2]])
    ea = truth.layer_EA if dev.layer_EA > 0 else 0.0
    law = Yeoh(truth.c2, truth.c3)
    markers = np.asarray(mesh.point_sets["markers"])
    mesh = with_sets(mesh, point_sets={"taps": taps})
    model = build_model(mesh, law, pads=pads, constraint_EA=ea)
    return Twin(truth, model, pad_x, taps, markers, base)


def model_form_differences(twin: Twin) -> list[dict]:
    """What the twin of twin.truth.body does differently from the estimator's model of it (its
    device file), with no effect on: [{"what", "estimator", "twin", "why"}], each physically
    motivated -- the gap calibration cannot fit away (experiments.lab.fidelity measures it)."""
    t, dev = twin.truth, dv.load(twin.truth.body)
    est_model_dofs = dv.device_model(dev).static.n_free
    diffs = [
        dict(what="mesh", estimator=f"{est_model_dofs} DOFs, cells <= {[float(c) for c in dev.mesh['max_cell']]} m",
             twin=f"{twin.model.static.n_free} DOFs, cells <= {TWIN_MAX_CELL[t.body]} m, min {TWIN_MIN_CELL[t.body]} m",
             why="a finer mesh than the estimator's, not nested in it: closer to the continuum"),
        dict(what="material law", estimator=f"{dev.material.law}, nu = {dev.material.nu}",
             twin=f"Yeoh, C20/C10 = {t.c2}, C30/C10 = {t.c3}, nu = {t.nu}",
             why="elastomers stiffen at large strain; Neo-Hookean is its small-strain limit"),
        dict(what="contact", estimator=f"pads of {dev.pads[0].radius * 1e3:g} mm radius at {list(dev.pad_names)}",
             twin=f"pads of {t.pad_radius * 1e3:g} mm radius every {PAD_STEP * 1e3:g} mm (a load between two split linearly)",
             why="a real indenter's contact is wider than a point and lands anywhere"),
        dict(what="sensor", estimator=f"readout {dev.readout['kind']} of point set {dev.readout['set']!r}",
             twin=f"ink strip: bend between taps of the deformed line smoothed over {SENSOR_SMOOTHING[t.body] * 1e3:g} mm",
             why="the sensor is a stiff strip that bridges dents shorter than its bending length"),
        dict(what="gravity", estimator="off", twin="on, across the stiff width (-y)",
             why="the body has weight; across its width it barely bends it"),
    ]
    if dev.layer_EA > 0:
        diffs.append(dict(what="constraint layer", estimator=f"EA = {dev.layer_EA:g} N", twin=f"EA = {t.layer_EA:g} N",
                          why="closer to the 3.2e5 N of the 0.2 x 8 mm steel strip; the estimator's penalty stays "
                              "softer for its Newton's conditioning"))
    return diffs


def pad_shares(twin: Twin, x: np.ndarray) -> np.ndarray:
    """Weights (n, n_pads) that place a unit load at each position x (n,) [m] by splitting it
    linearly between the two neighbouring grid pads (a load between pads is a blend of two
    4 mm bumps 2.5 mm apart, i.e. a slightly wider contact)."""
    x = np.atleast_1d(np.asarray(x, float))
    px = twin.pad_x
    if np.any(x < px[0] - 1e-12) or np.any(x > px[-1] + 1e-12):
        raise ValueError(f"load position outside the twin's pad grid [{px[0]}, {px[-1]}] m: {x}")
    i = np.clip(np.searchsorted(px, x) - 1, 0, len(px) - 2)
    a = (x - px[i]) / (px[i + 1] - px[i])
    w = np.zeros((len(x), len(px)))
    w[np.arange(len(x)), i] = 1 - a
    w[np.arange(len(x)), i + 1] = a
    return w


def twin_params(twin: Twin, pressure, forces):
    """Params of the twin for a chamber pressure [Pa] and grid pad forces (n_pads,) [N]."""
    t = twin.truth
    tilt = np.deg2rad(t.gravity_tilt_deg)
    gravity = G * np.array([0.0, -np.cos(tilt), -np.sin(tilt)])
    return make_params(twin.model, E=t.E, nu=t.nu, pressure=pressure, forces=forces, gravity=gravity,
                       density=t.density)


@jax.jit
def _base_moment(model: Model, u, params, base):
    """y-moment [N m] about the base centre of the dead external loads (pads, gravity) at their
    deformed points: the clamp carries it (pressure and the constraint layer are internal and
    self-equilibrated, so they add no net moment)."""
    x = model.nodes + full_displacement(model, u) - base
    return jnp.sum(jnp.cross(x, external_forces(model, params))[:, 1])


def _rotation_y(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros(theta.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    return R


class SolveFailed(RuntimeError):
    pass


# [N] a residual this small is converged whatever the loads: near zero load the relative test
# (rtol x |f_ext|) falls below the round-off floor of the stiff constraint layer (~1e-8 N)
ABS_RESIDUAL_TOL = 1e-6


def _accept(res) -> bool:
    return bool(res.converged) or bool(np.isfinite(res.residual_norm) and res.residual_norm < ABS_RESIDUAL_TOL)


def solve_history(twin: Twin, pressure: np.ndarray, forces: np.ndarray, progress=None) -> dict:
    """Quasi-static solves along a load history.

    pressure (n,) [Pa], forces (n, n_pads) [N] at n keyframes. Returns U (n, n_nodes, 3) [m]
    float32 nodal displacements, base_moment (n,) [N m], iterations (n,). Each keyframe starts
    from the previous state; when that fails, the load increment is subdivided (2, 4, ... 16
    sub-steps, each warm-started: a continuation along the actual load path), and only then
    solved from rest with load stepping. A frame that still fails raises SolveFailed naming it
    (a recording is never made of unconverged states)."""
    model = twin.model
    n = len(pressure)
    U = np.zeros((n,) + tuple(model.nodes.shape), np.float32)
    moment, iters = np.zeros(n), np.zeros(n, int)
    # 1e-6 of the load vector: far below the instruments' noise (markers ~0.1 mm of ~10 mm)
    cold = NewtonOptions(rtol=1e-6, stall_rtol=1e-5)
    # from a warm start the load path is not through zero: no load cutting, fail fast instead
    warm = NewtonOptions(rtol=1e-6, stall_rtol=1e-5, max_iters=30, max_step_iters=30, min_load_step=1.0)
    u = None
    prev = (0.0, np.zeros(forces.shape[1]))
    for k in range(n):
        p = twin_params(twin, pressure[k], forces[k])
        res = None if u is None else equilibrium(model, p, u0=u, options=warm)
        if res is None or not _accept(res):
            res = _continuation(twin, prev, (pressure[k], forces[k]), u, warm) if u is not None else None
        if res is None or not _accept(res):
            res = equilibrium(model, p, u0=None, options=cold)  # from rest, with load stepping
            if not _accept(res):
                raise SolveFailed(f"twin {twin.truth.rig}: keyframe {k} did not converge "
                                  f"(residual {float(res.residual_norm):.3g} N)")
        u = res.u
        prev = (pressure[k], forces[k])
        U[k] = np.asarray(full_displacement(model, u))
        moment[k] = float(_base_moment(model, u, p, jnp.asarray(twin.base)))
        iters[k] = int(res.iterations)
        if progress is not None:
            progress.update(1)
    return dict(U=U, base_moment=moment, iterations=iters)


def _continuation(twin: Twin, start, end, u, opts):
    """Warm-started sub-steps from loads `start` to `end` ((pressure, forces) pairs) from state u;
    the result of the last sub-step, or None."""
    for n_sub in (2, 4, 8, 16):
        v, res = u, None
        for j in range(1, n_sub + 1):
            a = j / n_sub
            p = twin_params(twin, (1 - a) * start[0] + a * end[0], (1 - a) * start[1] + a * end[1])
            res = equilibrium(twin.model, p, u0=v, options=opts)
            if not _accept(res):
                break
            v = res.u
        if res is not None and _accept(res):
            return res
    return None


def embedded(twin: Twin, points: np.ndarray):
    """(element (k,), N (k, n_en)) of reference points (k, 3) [m] in the twin's mesh."""
    emb = embed_points(twin.model.static.mesh, points, set_name="twin points")
    return emb.element, emb.N


def point_positions(twin: Twin, U: np.ndarray, points: np.ndarray, base_moment: np.ndarray | None = None) -> np.ndarray:
    """World positions (n, k, 3) [m] of material points (k, 3) over the history U (n, n_nodes, 3);
    with a compliant clamp (truth.clamp_k finite) the body is turned about the base by
    theta = M_y / k."""
    elem, N = embedded(twin, points)
    cells = np.asarray(twin.model.cells)[elem]          # (k, n_en)
    X = np.asarray(twin.model.nodes)[cells]              # (k, n_en, 3)
    x = np.einsum("ka,kai->ki", N, X)[None] + np.einsum("ka,nkai->nki", N, U[:, cells])
    k_rot = twin.truth.clamp_k
    if base_moment is not None and np.isfinite(k_rot):
        R = _rotation_y(np.asarray(base_moment) / k_rot)
        x = np.einsum("nij,nkj->nki", R, x - twin.base) + twin.base
    return x


def tap_angles(twin: Twin, U: np.ndarray) -> np.ndarray:
    """Tangent angle (n, 9) [rad] of the sensor at the taps in the x-z plane.

    The sensor is a thin strip glued along the body's sensor line: it follows the line's
    shape over wavelengths above SENSOR_SMOOTHING but bridges local dents (a pad pressing into
    the finger's base). So its tangent at a tap is that of a Gaussian-weighted local linear fit
    of the deformed line, sampled every 0.5 mm. (A rigid turn of the clamp adds the same angle
    to every tap, which segment bends do not see.)"""
    lam = SENSOR_SMOOTHING[twin.truth.body]
    length = float(np.max(twin.model.nodes[:, 0]))
    s = np.arange(0.0, min(SENSOR_TAPS[-1] + 3 * lam, length) + 1e-12, 0.0005)
    line = np.repeat(twin.taps[:1], len(s), 0)
    line[:, 0] = s
    x = point_positions(twin, U, line)  # (n, m, 3)
    d = (s[None, :] - SENSOR_TAPS[:, None]) / lam  # (9, m)
    w = np.exp(-0.5 * d ** 2)
    w /= w.sum(1, keepdims=True)
    sc = s[None, :] - (w * s[None, :]).sum(1, keepdims=True)  # centred arc parameter
    denom = (w * sc ** 2).sum(1)
    # slope of the weighted least-squares line through (s, x(s)) and (s, z(s))
    dx = np.einsum("tm,nm->nt", w * sc, x[..., 0]) / denom
    dz = np.einsum("tm,nm->nt", w * sc, x[..., 2]) / denom
    return np.arctan2(dz, dx)


def viscoelastic_loads(t: np.ndarray, loads: np.ndarray, prony: tuple) -> np.ndarray:
    """Effective elastic loads (n, m) of load histories (n, m) on a uniform grid t (n,) [s].

    Generalised Maxwell element with modulus E_inf (1 + sum g_i e^(-t/tau_i)) driven by the
    stress sigma(t) = load(t): sigma = E_inf (eps + sum_i q_i), q_i' = g_i eps' - q_i / tau_i.
    Returns E_inf eps(t) (the load the long-term elastic body would need for the same shape):
    under a held load it creeps from sigma / (1 + sum g) to sigma; its loop area grows with
    rate. Integrated with the exact exponential update for piecewise-linear eps."""
    if not prony:
        return np.asarray(loads, float)
    L = np.asarray(loads, float).reshape(len(t), -1)
    dt = float(t[1] - t[0])
    g = np.array([p[0] for p in prony])[:, None]
    tau = np.array([p[1] for p in prony])[:, None]
    a = np.exp(-dt / tau)
    gb = g * tau / dt * (1 - a)  # g_i * (1/dt) int_step e^{-(t_n - s)/tau_i} ds
    eps = np.zeros_like(L)
    eps[0] = L[0] / (1 + g.sum())  # a load present at t0 is taken as just applied
    q = g * eps[0][None]
    for n in range(1, len(t)):
        # sigma_n = e_n + sum_i [a_i q_i + gb_i (e_n - e_{n-1})], solved for e_n
        aq = a * q
        e = (L[n] - aq.sum(0) + gb.sum() * eps[n - 1]) / (1 + gb.sum())
        q = aq + gb * (e - eps[n - 1])[None]
        eps[n] = e
    return eps.reshape(np.shape(loads))
