"""Sim-to-real gap diagnosis: where a calibrated chain disagrees with recordings, which unmodelled
effect explains it, and how far the held-out gap shrinks once that effect is in the model.

The chain is the calibration's (calibration.chain on the batched reduced model): resistances ->
regressor -> shape targets -> estimate -> markers and (finger) force. Its residual on a frame is

    r_t = [(markers_t - camera_t) / MARKER_SCALE, (F_hat_t - F_t) / FORCE_SCALE]   (finger: force)

over the frames whose base estimate CONVERGED (the same frames for every model compared).

**Candidate effects** (`CANDIDATES`) are extensions of *this* model, written from what a modeller
knows of such rigs, not from the synthetic lab. Each has a few parameters whose zero means
"absent" (the extended chain at zero is the base chain exactly, tested) and acts at one stage:
- readings (before the regressor, on each session's resistance sequence): `time_offset`
  (the sensor stream read at t + delta, from its own samples), `sensor_drift` (a drift of
  log R per minute since the session start, and a relaxation: a high-pass part of log R with
  time constant RELAX_TAU_S scaled by an amplitude), `sensor_hysteresis` (a Prandtl-Ishlinskii
  operator's inverse on log R: plays at fixed thresholds HYSTERESIS_THRESHOLDS x that segment's
  spread, each with a weight >= 0 -- linear in the weights, so the score is smooth at the null;
  the reading is corrected by its plays' lags), `sensor_coupling` (neighbouring segments' resistances mixed by c: the
  correction subtracts c times the segment graph's Laplacian);
- measurements: `marker_offsets` (a constant in-plane offset per marker, taken off the camera
  markers, in the regressor's training targets too), `ft_bias_drift` (the force sensor's bias
  and drift per minute), the force and pressure streams' `time_offset` (where a force is recorded,
  tested on the mechanics path: the force's lag against the camera shows there);
- mechanics: `gravity` (a mount tilt putting g sin(tilt) into the bending plane),
  `material_stiffening` (the Yeoh-type higher-order term `fem_jax.materials.STIFFENING` at
  C20 / C10 in the reduced chain's energy: exact in E), `viscoelastic` (where a force is
  recorded: a Prony series of VISCO_TAUS_S on the load history; with the shape fixed by the
  sensor's targets, a linear viscoelastic body needs the elastic force F plus g_i (F - F_i),
  F_i the force low-passed at tau_i, so the recorded force is that of the estimate),
  `contact_location` (where a force is recorded: the push lands delta further along the body
  than the pad the estimator loads; for the same shape between the clamp and the contact the
  base moment is the same, so the force is F x / (x + delta), x the pad's position -- the lever
  arm's first-order model, the shape beyond the contact left as it is), `clamp_compliance`
  (where a force is recorded: a rotational spring at the clamp turns the whole body by
  theta = c M about the base point, M the recorded force's moment about the clamp, so the
  estimator is given the targets turned back by theta and its markers are turned by theta).
- the model itself: `discretisation` (where the refined mesh is small enough to train a reduced
  chain on, `refined_estimator`): the outputs blended (1 - w) base + w refined, w >= 0.
Effects not modelled here yet (UNTESTED; and those a recording lacks the stream for or whose
changed model is not at hand) are listed as `untested`, never as absent.

**The regressor re-adapts.** A sensor effect changes the regressor's training inputs too: the
regressor's output layer is a profile, refitted in closed form (ridge, RIDGE) on the training
session under each candidate, so that an effect the regressor's output layer would absorb in
calibration is not credited twice: targets(phi) use W0 + M(phi) - M(0), M the ridge solution,
W0 the calibrated layer (at phi = 0 exactly the calibration's regressor). The finger's log E
and log scale are nuisance parameters of the score and of every fit.

**Screening: the score test.** At the null the gradient of the fit split's loss
L = 1/2 sum_t |r_t|^2 is u = sum_t J_t^T r_t (J = dr/dphi by implicit differentiation of the
reduced chain and jacfwd of the readings, the regressor's profile and the measurements), with
the nuisance columns projected out of J. Frames at 30 Hz are correlated, so u is summed per
BLOCK_S block, each parameter studentised by its blocks' spread, and the null distribution is
that of random sign flips of whole blocks (a 20 s session has 10 blocks: too few for a
chi-square with an estimated variance); non-negative parameters are tested one-sided (only a
score that lowers the loss counts). A candidate passes the screen at p < ALPHA / (number
tested), Bonferroni.

**Two paths.** Sensor-side effects are tested on the whole chain; a mechanical one (gravity,
stiffening, viscoelasticity, the force sensor's bias), where a force is recorded, on the
mechanics path -- the camera's shape as the estimator's target, so the sensor path's error does
not drown how shape and force go together (`path_of`); each path has its own weights and gap.

**Fit, held-out verdict, forward selection.** A passing candidate is fitted (Gauss-Newton on the
fit split, with the already named effects and the nuisance) and scored on the held-out split:
`present` needs the screen, a held-out reduction of the mean squared gap of at least
MIN_REDUCTION, and a fitted value whose 95 % interval (block sandwich) excludes zero in at least
one parameter (added after the first blind validation run named sensor relaxation on the
viscoelastic strip with both its intervals across zero: CHANGELOG), and isolation from every
rival on its path: its gain on the fit split, block by block (what its fit explains beyond the
refit of the current model and the nuisance alone; a rival not fitted in that round has its
one-step gain at the null, the nuisance projected out), must beat each other
candidate's by a block sign-flip test at ALPHA (`isolation_p`; a candidate that passes all but
this is `not_detectable`: the data hold the effect but not which one it is -- fault isolation
names an effect it cannot tell from another as such, not by a guess); of the passing candidates,
the present one whose fit lowers the fit split's loss most
(the screen's p-values saturate with 10 blocks and do not rank) is switched on and the rest re-screened (greedy
forward selection, held-out stopping). Otherwise an effect whose fitted interval (95 %, block
sandwich covariance) lies inside its RELEVANCE (a magnitude too small to matter) is `absent`;
one whose interval reaches past it is `not_detectable` at this noise level. These thresholds are
fixed here, before any validation run.

**Where.** The held-out residual's shares by marker (along the body), by phase (loading /
unloading), rate, time since the session start, at zero load, and (finger) by pressure and force
level; and split between the sensor path (regressor) and the mechanics (the camera's own shape
vector as the target). Each share with a block-bootstrap interval (BLOCK_S blocks resampled).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve
from scipy.optimize import lsq_linear

from fem_jax import batch as bt
from fem_jax.estimator import Status

from . import chain as ch
from . import identify as idf
from . import regressors as rg
from .frames import base_point, nominal_shape_vector

BLOCK_S = 2.0  # [s] correlation blocks of the score's variance and of the bootstrap
ALPHA = 0.05  # family-wise level of the screen (Bonferroni over the candidates tested)
MIN_REDUCTION = 0.03  # a present effect cuts the held-out mean squared gap by at least 3 %
# a held-out gap of which more than this share lies on frames outside the readings' training range
# is reported as the training data's reach, not an unmodelled effect (`coverage_note`)
COVERAGE_SHARE = 0.5
RIDGE = 1e-2  # the output layer's profile: ridge weight relative to mean feature energy
RELAX_TAU_S = 5.0  # [s] the relaxation's time constant (carbon-ink gauges: seconds)
GRAVITY = 9.81  # [m/s^2]
FIT_ITERS = 5  # Gauss-Newton iterations of a candidate's fit
N_BOOT = 200  # bootstrap resamples of the shares
# the hysteresis' play thresholds [x the segment's log-R spread]: geometric, from about the
# reading's noise (one count per sample is 0.03-0.16 of the strip's spreads) to a loop whose branches
# join only after most of the range (a segment's excursion is ~+-2 spreads); a play's width itself has a
# kink at zero, where its derivative follows each sample's noise, so the widths are fixed and only
# the weights are fitted, as Prandtl-Ishlinskii models are identified
HYSTERESIS_THRESHOLDS = (0.1, 0.2, 0.4, 0.8, 1.6)
MAX_EFFECTS = 4  # forward selection stops after this many present effects
# a present effect may leave at most 5 % of the held-out frames unestimated (compared on the
# frames both models estimate): frames at the edge of the reduced model's training box move in
# and out of it with the targets (the base already loses ~1 % of the strip's test frames)
MAX_LOST = 0.05
# the base model must estimate at least this share of the fit and held-out frames: a diagnosis
# of what it fails on is no diagnosis (`NotEstimated`)
MIN_ESTIMATED = 0.5
# where each effect acts (the "where" dimension its residual should stand out in), fixed before
# any validation run: the location check of experiments.validate_diagnosis
EXPECTED_DIMENSION = {
    "sensor_hysteresis": "phase", "sensor_drift": "time", "sensor_coupling": "body", "time_offset": "rate",
    "marker_offsets": "load", "gravity": "load", "ft_bias_drift": "force", "clamp_compliance": "body",
    "viscoelastic": "rate", "material_stiffening": "load", "contact_location": "body", "wall_thickness": "pressure",
    "discretisation": "load",
}
UNTESTED = ("wall_thickness",)
# the discretisation candidate's changed model: the same body on its mesh with every grid cell
# split REFINE**3 times, where that has at most REFINED_MAX_DOFS free DOFs (its reduced chain is
# trained on full-order solves of it: the strip's 1,188 DOFs become 6,600, trained in ~4 min;
# the bellows finger's 39,663 would become ~300,000). Elsewhere discretisation is untested.
REFINE = 2
REFINED_MAX_DOFS = 20_000
EFFECTS = tuple(EXPECTED_DIMENSION)   # every effect the lab's configs name, and discretisation
VISCO_TAUS_S = (0.5, 5.0)  # [s] the Prony terms' relaxation times (silicones: a fast and a slow one)


class Candidate(NamedTuple):
    """A model extension: its parameter names, units, RELEVANCE (per parameter: a magnitude
    below which the effect does not matter, the 'absent' bound), whether all its parameters
    are >= 0 (one-sided test, fit clipped at 0), and present_at_rest: an effect told from the
    model's own form error by acting in the undeformed state too (a model-form error vanishes
    at rest): its screen also projects out, per residual component, a term proportional to
    the body's deflection, so that constants fitted to a load-dependent model error are not
    credited to it.

    A mechanical effect changes how shape and force go together, and the sensor path's error
    (regressor -> targets) would drown it: where a force is recorded it is screened, fitted and
    scored on the mechanics path (the camera's own shape as the target, `evaluate`'s
    use_camera_targets), as the paper compares camera-based and sensor-based force estimates."""

    name: str
    params: tuple
    units: tuple
    relevance: tuple
    nonnegative: bool = False
    present_at_rest: bool = False
    mechanical: bool = False   # shows in how shape and force go together: tested on the MECHANICS path where a force is recorded


def candidates(streams: tuple, n_markers: int, changed_models: tuple = ()) -> tuple[Candidate, ...]:
    """The candidate effects that apply to recordings with these instrument streams (besides
    the camera, the reference: "sensor" and, where recorded, "pressure" and "force"; the finger
    adds a time offset for each, the force sensor's bias and drift, and viscoelasticity, which
    only a recorded force shows). Relevance: 10 ms (a third of a camera frame); 1 % of a
    segment's spread for each hysteresis play's lag (weight x threshold) and the coupling; relaxation 2 % and drift
    0.5 %/min of log R; 0.1 mm a marker axis; 1 deg of tilt; C20 / C10 = 0.2 (it adds ~0.6 % to
    the energy density at 10 % uniaxial strain); 0.02 N and 0.02 N/min of force bias and drift;
    0.5 mm of contact-point offset; 1 % overstress per Prony term; a clamp compliance of
    0.003 rad/(N m) (0.1 mm at the tip of an 85 mm body under a 0.4 N m base moment).
    changed_models: the mesh-changing candidates whose changed model is at hand
    (`discretisation`: blend weight w toward the refined mesh's chain, relevance 0.1)."""
    streams = tuple(s for s in ("sensor", "pressure", "force") if s in streams)
    out = [
        Candidate("sensor_hysteresis", tuple(f"w_{r:g}" for r in HYSTERESIS_THRESHOLDS), ("-",) * len(HYSTERESIS_THRESHOLDS),
                  tuple(0.01 / r for r in HYSTERESIS_THRESHOLDS), True),
        Candidate("sensor_drift", ("relax_amplitude", "drift_per_min"), ("-", "1/min"), (0.02, 0.005)),
        Candidate("sensor_coupling", ("c",), ("-",), (0.01,), True),
        # where a force is recorded, its lag against the camera shows on the mechanics path, and
        # there only: on the chain path the regressor, trained on the same lagged readings, takes
        # the sensor's lag in (strip: 4 ms fitted for 64 ms), and a 188 ms force lag passed for
        # a 0.5 s Prony term (finger_time_offset_x4, session 25). The sensor's own offset is not
        # seen on that path: it is left out of the reported parameters there (`_seen`).
        Candidate("time_offset", tuple(f"{s}_s" for s in streams), ("s",) * len(streams), (0.01,) * len(streams),
                  mechanical="force" in streams),
        Candidate("marker_offsets", tuple(f"m{k}_{a}" for k in range(n_markers) for a in "xz"),
                  ("m",) * 2 * n_markers, (1e-4,) * 2 * n_markers, present_at_rest=True),
        # a mount tilt loads the body at rest too (its weight), a model-form error vanishes with
        # the load: without that projection the bellows finger's stiffer-than-modelled response
        # to its never-zero pressure passed for a 17 deg tilt on every no-effect recording
        Candidate("gravity", ("tilt_deg",), ("deg",), (1.0,), present_at_rest=True, mechanical=True),
        Candidate("material_stiffening", ("c20_over_c10",), ("-",), (0.2,), True, mechanical=True),
    ]
    if "force" in streams:
        out.append(Candidate("ft_bias_drift", ("bias_n", "drift_n_per_min"), ("N", "N/min"), (0.02, 0.02),
                             mechanical=True))
        out.append(Candidate("contact_location", ("offset_m",), ("m",), (5e-4,), mechanical=True))
        out.append(Candidate("clamp_compliance", ("rad_per_nm",), ("rad/(N m)",), (3e-3,), True, mechanical=True))
        out.append(Candidate("viscoelastic", tuple(f"g_{tau:g}s" for tau in VISCO_TAUS_S), ("-",) * len(VISCO_TAUS_S),
                             (0.01,) * len(VISCO_TAUS_S), True, mechanical=True))
    if "discretisation" in changed_models:
        out.append(Candidate("discretisation", ("w",), ("-",), (0.1,), True, mechanical=True))
    return tuple(out)


def untested(lay) -> list:
    """The effects this diagnosis cannot test: not modelled, or not in its layout (no stream)."""
    names = {c.name for c in lay.cands}
    return [e for e in EFFECTS if e not in names]


class Layout(NamedTuple):
    """Where each candidate's parameters sit in the one parameter vector phi (P,)."""

    cands: tuple

    @property
    def size(self) -> int:
        return sum(len(c.params) for c in self.cands)

    @property
    def slices(self) -> dict:
        """{candidate name: slice of phi}, in the candidates' order."""
        ends = np.cumsum([0] + [len(c.params) for c in self.cands])
        return {c.name: slice(int(a), int(b)) for c, a, b in zip(self.cands, ends[:-1], ends[1:])}

    def get(self, phi, name):
        s = self.slices.get(name)
        return jnp.zeros(0) if s is None else phi[s]


def layout(cands) -> Layout:
    return Layout(tuple(cands))


# ---------------------------------------------------------------- the sessions' data


class Session(NamedTuple):
    """One session's arrays for the diagnosis (JAX, float64): t (n,) camera times [s]; rows (n_v,)
    the frames with a regressor input; sensor_t (n_s,), sensor_R (n_s, n_seg) the sensor stream on
    its own clock [s, ohm]; markers (n, K, 2) [m]; pressure_t, pressure (finger) and force_t,
    force: their streams (empty where not recorded); pad_x (n,) contact point [m] (finger; NaN
    in a session without contact)."""

    t: jax.Array
    rows: np.ndarray
    sensor_t: jax.Array
    sensor_R: jax.Array
    markers: jax.Array
    pressure_t: jax.Array
    pressure: jax.Array
    force_t: jax.Array
    force: jax.Array
    pad_x: np.ndarray


# frames used per session: every frame (30 Hz) for a device with one reduced problem, every
# third (10 Hz) for one with a problem per contact point (the finger, whose reduced Newton step
# also costs ~15x the strip's); neighbouring frames at 30 Hz carry nearly the same shape, and
# the blocks of BLOCK_S keep the statistics honest either way
FRAME_STRIDE = {"all": 1, "one": 3}


def session(data: idf.RigData, name: str, stride: int = 1) -> Session:
    """Session `name` of prepared data, its frames with a regressor input taken every stride-th."""
    rec, f = data.recordings[name], data.frames[name]
    st = rec.streams
    a = lambda v: jnp.asarray(np.asarray(v, float))
    empty = jnp.zeros(0)
    # a session without an arm (pad -1: the sweeps, the hand pushes' training session) has no
    # contact point: pad -1 indexes the NaN appended (`calibration.chain.contact_groups`)
    pad_x = np.array(f.pads + (np.nan,))[f.pad]
    return Session(a(f.t), np.asarray(data.valid[name])[::stride], a(st["sensor"]["t"]), a(rec.resistance_ohm), a(f.markers),
                   a(st["pressure"]["t"]) if "pressure" in st else empty,
                   a(st["pressure"]["pressure_pa"]) if "pressure" in st else empty,
                   a(st["force"]["t"]) if "force" in st else empty,
                   a(st["force"]["force_n"]) if "force" in st else empty, pad_x)


def _interp(t, ts, values):
    """Linear interpolation of a stream (ts (n_s,), values (n_s,) or (n_s, c)) at t (n,)."""
    if values.ndim == 1:
        return jnp.interp(t, ts, values)
    return jax.vmap(lambda v: jnp.interp(t, ts, v), in_axes=1, out_axes=1)(values)


def _play(x, width):
    """A play (backlash) operator along time on each column of x (n, c) with half-widths
    width (c,): y_t = clip(y_{t-1}, x_t - w, x_t + w), y_0 = x_0 -- the output lags the input
    by w once it moves (it starts relaxed: the sensor has rested at its first reading)."""
    def step(y, xt):
        y = jnp.clip(y, xt - width, xt + width)
        return y, y
    return jnp.concatenate([x[:1], jax.lax.scan(step, x[0], x[1:])[1]])


def _lowpass(x, dt, tau):
    """First-order low-pass (time constant tau [s]) along time of x (n, c) sampled at steps dt (n-1,)."""
    def step(y, inp):
        xt, h = inp
        a = h / (tau + h)
        y = y + a * (xt - y)
        return y, y
    return jnp.concatenate([x[:1], jax.lax.scan(step, x[0], (x[1:], dt))[1]])


def readings(lay: Layout, phi, s: Session, spread) -> jax.Array:
    """The session's resistances (n, n_seg) [ohm] at the camera frames as the extended sensor
    model corrects them (phi = 0: the stream interpolated at the camera times, as
    calibration.frames does). spread (n_seg,): each segment's log-R spread on the training
    session (the hysteresis thresholds' unit)."""
    delay = lay.get(phi, "time_offset")
    t = s.t + (delay[0] if delay.size else 0.0)
    x = jnp.log(_interp(t, s.sensor_t, s.sensor_R))
    drift = lay.get(phi, "sensor_drift")
    if drift.size:
        a, rate = drift[0], drift[1]
        x = x - rate * (s.t - s.t[0])[:, None] / 60.0
        x = x - a * (x - _lowpass(x, jnp.diff(s.t), RELAX_TAU_S))
    hyst = lay.get(phi, "sensor_hysteresis")
    if hyst.size:
        # a Prandtl-Ishlinskii reading H[u] = u - sum_g w_g (u - P_g[u]) lags the strain u; to
        # first order in the weights u = x + sum_g w_g (x - P_g[x]): the narrow plays give the
        # inverse's steep branch just after a reversal, the wide ones its rounding (a low-pass on
        # the plays' input, against the reading's noise, took that branch away: CHANGELOG)
        r = jnp.asarray(HYSTERESIS_THRESHOLDS)[:, None] * spread[None, :]        # (G, n_seg)
        lag = x[:, None, :] - _play(jnp.tile(x, (1, len(r))), r.reshape(-1)).reshape(x.shape[0], len(r), x.shape[1])
        x = x + jnp.einsum("g,ngc->nc", hyst, lag)
    R = jnp.exp(x)
    coup = lay.get(phi, "sensor_coupling")
    if coup.size:
        lap = jnp.zeros_like(R).at[:, 1:].add(R[:, :-1] - R[:, 1:]).at[:, :-1].add(R[:, 1:] - R[:, :-1])
        R = R - coup[0] * lap
    return R


def camera_markers(lay: Layout, phi, s: Session) -> jax.Array:
    """Camera markers (n, K, 2) [m] with the modelled constant offsets taken off."""
    off = lay.get(phi, "marker_offsets")
    return s.markers - off.reshape(-1, 2) if off.size else s.markers


def measured_force(lay: Layout, phi, s: Session) -> jax.Array:
    """The force-torque reading (n,) [N] at the camera frames, corrected for its modelled
    offset in time, bias and drift (zeros where no force was recorded)."""
    if not s.force.size:
        return jnp.zeros_like(s.t)
    delay = lay.get(phi, "time_offset")
    F = jnp.interp(s.t + (delay[2] if delay.size > 2 else 0.0), s.force_t, s.force)
    bd = lay.get(phi, "ft_bias_drift")
    if bd.size:
        F = F - bd[0] - bd[1] * (s.t - s.t[0]) / 60.0
    return F


def known_pressure(lay: Layout, phi, s: Session, lo, hi) -> jax.Array:
    """The chamber pressure (n,) [Pa] at the camera frames (its stream at t + delta), clipped to
    the estimator's range as calibration.chain.measured_pressure does within its noise band."""
    if not s.pressure.size:
        return jnp.zeros_like(s.t)
    delay = lay.get(phi, "time_offset")
    return jnp.clip(jnp.interp(s.t + (delay[1] if delay.size > 1 else 0.0), s.pressure_t, s.pressure), lo, hi)


def model_params(est: ch.Estimator, lay: Layout, phi, nuisance):
    """fem_jax Params for nuisance (log E, log scale), the mount tilt and the stiffening."""
    p = ch.fem_params(est, ch.ModelParams(nuisance[0], nuisance[1]))
    tilt = lay.get(phi, "gravity")
    if tilt.size:
        p = p._replace(gravity=jnp.stack([0.0, 0.0, -GRAVITY * jnp.sin(jnp.deg2rad(tilt[0]))]))
    stiff = lay.get(phi, "material_stiffening")
    if stiff.size:
        p = p._replace(stiffening=stiff[0])
    return p


def viscoelastic_force(lay: Layout, phi, t, F) -> jax.Array:
    """The force (n,) [N] a viscoelastic body needs to hold the shapes whose elastic force is F
    (n,) [N] at times t (n,) [s]: F + sum_i g_i (F - lowpass_tau_i F) (the Prony series' overstress
    of a body deforming along one shape family; linear in F, so columns of derivatives pass
    through it too: give F (n, c))."""
    g = lay.get(phi, "viscoelastic")
    if not g.size:
        return F
    X = F if F.ndim == 2 else F[:, None]
    out = X + sum(gi * (X - _lowpass(X, jnp.diff(t), tau)) for gi, tau in zip(g, VISCO_TAUS_S))
    return out if F.ndim == 2 else out[:, 0]


def contact_force(lay: Layout, phi, pad_x, F) -> jax.Array:
    """The force (n,) [N] (or columns (n, c)) at a contact delta further along the body than the
    pads at pad_x (n,) [m] that hold the same base moment as F at the pad: F x / (x + delta)."""
    d = lay.get(phi, "contact_location")
    if not d.size:
        return F
    # a frame without contact (NaN) has no lever arm to correct: ratio 1 (kept finite in both
    # branches of the where, so that its derivative is too)
    free = jnp.isnan(pad_x)
    x = jnp.where(free, 1.0, pad_x)
    ratio = jnp.where(free, 1.0, x / (x + d[0]))
    return F * (ratio if F.ndim == 1 else ratio[:, None])


def force_model(lay: Layout, phi, t, pad_x, F) -> jax.Array:
    """The force (n,) [N] the force sensor sees for the estimate's elastic force F (n,) or columns
    of its derivatives (n, c): the contact offset's lever arm, then the viscoelastic overstress
    (both linear in F)."""
    return viscoelastic_force(lay, phi, t, contact_force(lay, phi, pad_x, F))


def clamp_rotation(ctx, lay: Layout, phi, s: Session) -> jax.Array:
    """theta (n,) [rad] of the body about the clamp at every camera frame of session s: the
    clamp compliance c [rad/(N m)] times the base moment of the recorded force (corrected as
    `measured_force` corrects it) at the frame's contact point, signed so that theta turns the
    body the way the push does (positive: +x towards +z)."""
    c = lay.get(phi, "clamp_compliance")
    if not c.size:
        return jnp.zeros_like(s.t)
    push_z = float(np.mean(np.asarray(ctx.est.model.pad_dirs)[:, 2]))
    arm = jnp.nan_to_num(jnp.asarray(s.pad_x))  # no contact (NaN): no moment
    return c[0] * measured_force(lay, phi, s) * arm * push_z


def rotate_about_base(device, pts, theta) -> jax.Array:
    """Points (n, k, 2) (x, z) [m] turned by theta (n,) [rad] about the device's base point."""
    b = jnp.asarray(base_point(device))
    c, sn = jnp.cos(theta)[:, None], jnp.sin(theta)[:, None]
    x, z = pts[..., 0] - b[0], pts[..., 1] - b[1]
    return jnp.stack([b[0] + c * x - sn * z, b[1] + sn * x + c * z], -1)


def body_targets(device, tg, theta) -> jax.Array:
    """The shape vector (n, m) measured in the world turned back by theta (n,) into the body's
    clamped frame: angles less theta, positions turned by -theta about the base point."""
    if device.readout["kind"] == "angles":
        return tg - theta[:, None]
    return rotate_about_base(device, tg.reshape(tg.shape[0], -1, 2), -theta).reshape(tg.shape)


def _fill_unconverged(F, ok):
    """F (n,) or (n, c) with the frames not ok linearly interpolated (per column) from the ok ones:
    a history filter must not carry a NaN forward (those frames' own residuals are masked out;
    a derivative filled the same way is the filled value's derivative)."""
    F = np.asarray(F, float)
    if ok.all() or not ok.any():
        return np.nan_to_num(F)
    i = np.arange(len(F))
    if F.ndim == 1:
        return np.interp(i, i[ok], F[ok])
    return np.stack([np.interp(i, i[ok], F[ok, k]) for k in range(F.shape[1])], 1)


# ---------------------------------------------------------------- the chain and its Jacobians


@dataclass(frozen=True, eq=False)
class Context:
    """Everything the diagnosis holds fixed: the estimator and its reduced chain, the calibrated
    regressor, the calibrated (log E, log scale), the sessions, and the candidates' layout;
    alts: {candidate name: (Estimator, ReducedChain)} of the changed models that mesh-changing
    candidates blend with (`refined_estimator`)."""

    est: ch.Estimator
    red: ch.ReducedChain
    reg: object
    nuisance0: jax.Array
    sessions: dict
    lay: Layout
    spread: jax.Array
    M0: jax.Array
    alts: dict = dataclasses.field(default_factory=dict)

    @property
    def rig(self) -> str:
        return self.est.rig

    @property
    def device(self):
        return self.est.device


def _ridge_solve(Ha, Yn, reg):
    """(Cholesky factor of the normal matrix, ridge solution M (p, m))."""
    cf = cho_factor(Ha.T @ Ha + jnp.diag(reg))
    return cf, cho_solve(cf, Ha.T @ Yn)


@jax.custom_jvp
def _ridge(Ha, Yn, reg):
    """argmin_M |Ha M - Yn|^2 + sum_j reg_j |M_j|^2: (p, m) for Ha (n, p), Yn (n, m), reg (p,)."""
    return _ridge_solve(Ha, Yn, reg)[1]


@_ridge.defjvp
def _ridge_jvp(primals, tangents):
    # the normal matrix's tangent dA = dHa^T Ha + Ha^T dHa + diag(dreg) is never formed: only dA M
    # is needed, a few matrix-vector products (O(n p m) per direction against O(n p^2): the
    # strip's ensemble has p = 2305 features, so forming dA cost ~20 GFLOP per direction)
    Ha, Yn, reg = primals
    dHa, dYn, dreg = tangents
    cf, M = _ridge_solve(Ha, Yn, reg)
    R = Yn - Ha @ M
    dM = cho_solve(cf, dHa.T @ R + Ha.T @ (dYn - dHa @ M) - dreg[:, None] * M)
    return M, dM


def _profile_solution(H, norm, device, lay: Layout, phi, train: Session) -> jax.Array:
    """Ridge solution M(phi) ((n_feat + 1), m) of the regressor's output layer on the training
    session, from its features H (one row per frame of train.rows; norm: the regressor's target
    normalisation) and its camera shapes under phi, in normalised target units (last row: the
    bias)."""
    Y = nominal_shape_vector(device, camera_markers(lay, phi, train))[train.rows]
    Yn = (Y - norm.y_mean) / norm.y_std
    Ha = jnp.concatenate([H, jnp.ones((H.shape[0], 1))], 1)
    lam = RIDGE * jnp.mean(jnp.sum(H * H, 1))
    return _ridge(Ha, Yn, lam * jnp.ones(Ha.shape[1]).at[-1].set(0.0))


def _features_at(reg, device, lay: Layout, phi, s: Session, spread) -> jax.Array:
    """The regressor's features (n_v, n_feat) at session s's frames s.rows, from its readings
    under phi (computed on the whole stream: the sensor model has a history), only the frames
    asked for passed through the network."""
    X = idf.regressor_inputs(device, readings(lay, phi, s, spread))
    return rg.features(reg, X[s.rows - (s.t.shape[0] - X.shape[0])])  # a window ends at its frame


def _targets_split(reg, device, lay: Layout, phi_sensor, phi_camera, train: Session, s: Session, spread, M0):
    """Regressor targets (n_v, m) of session s, its output layer profiled (module docstring):
    W0 + M(phi) - M(0), with the readings corrected by phi_sensor and the training session's
    camera shapes by phi_camera (both (P,); the same phi but for the Jacobian's split)."""
    last = rg.output_layer(reg)
    H_train = _features_at(reg, device, lay, phi_sensor, train, spread)
    dM = _profile_solution(H_train, reg.norm, device, lay, phi_camera, train) - M0
    H = _features_at(reg, device, lay, phi_sensor, s, spread)
    out = H @ (last.w + dM[:-1]) + last.b + dM[-1]
    return reg.norm.y_mean + reg.norm.y_std * out


@partial(jax.jit, static_argnames=("device", "lay"))
def _targets(reg, device, lay: Layout, phi, train: Session, s: Session, spread, M0):
    return _targets_split(reg, device, lay, phi, phi, train, s, spread, M0)


# the candidates whose parameters enter the regressor's input (the readings), and those that
# enter only its profile's training shapes (the camera's markers); the rest leave the targets alone
READING_EFFECTS = ("sensor_hysteresis", "sensor_drift", "sensor_coupling", "time_offset")
CAMERA_EFFECTS = ("marker_offsets",)


def _columns_of(lay: Layout, names) -> np.ndarray:
    """The columns of phi that the named candidates' parameters occupy (`_columns`' of those)."""
    cols, _ = _columns(lay)
    return np.concatenate([cols[n] for n in names if n in cols] or [np.zeros(0, int)]).astype(int)


@partial(jax.jit, static_argnames=("device", "lay", "columns"))
def _targets_jacobian(reg, device, lay: Layout, phi, train: Session, s: Session, spread, M0, columns: tuple):
    """(targets (n_v, m), d targets / d phi[columns] (n_v, m, len(columns))), by forward mode over only the columns
    that enter: the regressor's features carry tangents for the readings' few parameters alone,
    the marker offsets only the ridge profile's training shapes (the strip: 9 of its 33
    parameters reach the readings; a fit of the marker offsets needs no feature tangent)."""
    cols = np.asarray(columns, int)
    rd = np.flatnonzero(np.isin(cols, _columns_of(lay, READING_EFFECTS)))    # positions in columns
    cm = np.flatnonzero(np.isin(cols, _columns_of(lay, CAMERA_EFFECTS)))
    f = lambda ps, pc: _targets_split(reg, device, lay, ps, pc, train, s, spread, M0)
    twice = lambda y: (y, y)   # the targets themselves come with a Jacobian's primal work
    if not (rd.size or cm.size):
        tg = f(phi, phi)
        return tg, jnp.zeros(tg.shape + (len(cols),))
    J, tg = None, None
    if rd.size:
        J_rd, tg = jax.jacfwd(lambda v: twice(f(phi.at[cols[rd]].set(v), phi)), has_aux=True)(phi[cols[rd]])
        J = jnp.zeros(tg.shape + (len(cols),)).at[..., rd].set(J_rd)
    if cm.size:
        J_cm, tg = jax.jacfwd(lambda v: twice(f(phi, phi.at[cols[cm]].set(v))), has_aux=True)(phi[cols[cm]])
        J = (jnp.zeros(tg.shape + (len(cols),)) if J is None else J).at[..., cm].set(J_cm)
    return tg, J


def targets(ctx: Context, phi, name: str, jacobian: bool = False, columns=None):
    """Session `name`'s regressor targets (n_v, m) under phi, or (jacobian) the targets and their
    Jacobian (n_v, m, len(columns)) in the phi columns asked for (default all)."""
    args = (ctx.reg, ctx.device, ctx.lay, phi, ctx.sessions["train"], ctx.sessions[name], ctx.spread, ctx.M0)
    if not jacobian:
        return _targets(*args)
    return _targets_jacobian(*args, tuple(int(c) for c in (np.arange(ctx.lay.size) if columns is None else columns)))


def refined_estimator(est: ch.Estimator) -> ch.Estimator | None:
    """The estimator of the same device on its mesh refined REFINE times (the discretisation
    candidate's changed model), or None: a device meshed from a file (nothing to refine) or one
    whose refined mesh would exceed REFINED_MAX_DOFS."""
    if "surface" not in est.device.mesh or est.model.static.n_free * REFINE ** 3 > REFINED_MAX_DOFS:
        return None
    fine = ch.make_estimator(est.device, refine=REFINE)
    return fine if fine.model.static.n_free <= REFINED_MAX_DOFS else None


def make_context(est, red, reg, mp: ch.ModelParams, data: idf.RigData, cands=None, alts=None) -> Context:
    """The diagnosis' Context of the calibration (reg, mp) of the recordings data on the
    estimator est and its reduced chain red; cands: the candidates (default: those the
    recordings' streams and the changed models in alts allow)."""
    alts = dict(alts or {})
    streams = set().union(*(rec.streams for rec in data.recordings.values()))
    cands = candidates(tuple(streams), data.frames["train"].markers.shape[1], tuple(alts)) if cands is None else cands
    lay = layout(cands)
    # the training session keeps every frame: it is the regressor's profile, not a residual
    stride = FRAME_STRIDE[data.device.contact]
    sessions = {s: session(data, s, 1 if s == "train" else stride) for s in data.frames}
    spread = jnp.asarray(np.log(data.frames["train"].resistance).std(axis=0))
    phi0 = jnp.zeros(lay.size)
    H0 = _features_at(reg, data.device, lay, phi0, sessions["train"], spread)
    M0 = _profile_solution(H0, reg.norm, data.device, lay, phi0, sessions["train"])
    return Context(est, red, reg, jnp.stack([mp.log_E, mp.log_scale]), sessions, lay, spread, M0, alts)




@partial(jax.jit, static_argnames=("spec",))
def _outputs_jvp(rm, spec, params, targets_, known, result, d_params, d_targets, d_known):
    """Force (n,) and markers (n, K, 2) of converged batch estimates `result`, and their
    derivatives (D_p + D_i, n) and (D_p + D_i, n, K, 2) along D_p directions in the model's
    parameters (d_params: Params with leading axis D_p) then D_i directions in the inputs
    (d_targets (D_i, n, m), d_known (D_i, n, n_known)), each set vmapped (the primal work once).
    The two sets are separate jvps because a direction that moves no parameter then carries no
    tangent through the parameters: those would be third derivatives of the energy (the
    reduced tangent's derivative in E, scale, tilt), paid for every target direction."""
    f = lambda p, t, k: bt.implicit_batch(rm, spec, p, t, k, result)
    lam, mk = f(params, targets_, known)
    along_params = lambda dp: jax.jvp(lambda p: f(p, targets_, known), (params,), (dp,))[1]
    along_inputs = lambda dt, dk: jax.jvp(lambda t, k: f(params, t, k), (targets_, known), (dt, dk))[1]
    dlam_p, dmk_p = jax.vmap(along_params)(d_params)
    dlam_i, dmk_i = jax.vmap(along_inputs)(d_targets, d_known)
    dlam, dmk = jnp.concatenate([dlam_p, dlam_i]), jnp.concatenate([dmk_p, dmk_i])
    return lam[:, -1], mk[:, :, (0, 2)], dlam[:, :, -1], dmk[:, :, :, (0, 2)]


class Evaluation(NamedTuple):
    """One session's residual and its Jacobian: r (n_v, d) [MARKER_SCALE, FORCE_SCALE units],
    J (n_v, d, P) = dr/dphi, N (n_v, d, 2) = dr/d(log E, log scale), ok (n_v,) converged."""

    r: np.ndarray
    J: np.ndarray | None
    N: np.ndarray | None
    ok: np.ndarray


def _chain_outputs(est, red, lay: Layout, phi, nuisance, pad_x, tg, known, dk_all, K: int, jacobian: bool,
                   columns, T):
    """One reduced chain's estimates of the frames with targets tg (n, m) and known values known
    (n, n_known) (pad_x (n,): their contact points [m]; dk_all (n, P): d known / d phi): markers
    (n, K, 2) [m], force (n,) [N], ok (n,) converged, and (jacobian) the outputs' derivatives
    along the target directions T (n, m, D_t) (n, d, D_t) and along (nuisance, phi[columns])
    (n, d, 2 + len(columns)) through the model's parameters and the known values (the targets'
    own dependence on phi is the caller's)."""
    n, P = len(tg), lay.size
    columns = np.asarray(columns, int)
    sel_cols = np.concatenate([[0, 1], 2 + columns]).astype(int)   # of (nuisance, phi)
    force = est.moving_contact
    d = 2 * K + (1 if force else 0)
    params = model_params(est, lay, phi, nuisance)
    force_pred = np.zeros(n)
    markers = np.zeros((n, K, 2))
    ok = np.zeros(n, bool)
    D_t = T.shape[2] if jacobian else 0
    dout_dt = np.zeros((n, d, D_t))
    dout_dp = np.zeros((n, d, len(sel_cols)))
    # tangent directions: each target component, the model parameters that move (the nuisance
    # log E, log s and the tilt), and the pressure's time offset through the known value
    dparams = jax.jacfwd(lambda v: model_params(est, lay, v[2:], v[:2]))(jnp.concatenate([nuisance, phi]))
    # the stiffening term at zero weight changes no solution but costs every Newton step its
    # Hessians: the solves leave it out, and it stays in only where its derivative is asked for
    # (in a Jacobian, kept only where the stiffening's own column is asked for: they are much of its cost)
    stiff = lay.get(phi, "material_stiffening")
    solve_params = params._replace(stiffening=None) if stiff.size and float(stiff[0]) == 0.0 else params
    stiff_asked = stiff.size and bool(np.isin(lay.slices["material_stiffening"].start, columns))
    if not (jacobian and stiff_asked):
        params, dparams = solve_params, dparams._replace(stiffening=None) if solve_params.stiffening is None else dparams
    # (positions in sel_cols of) the parameters asked for that move the model, and the known
    # values' directions among the columns asked for
    moving = [i for i, j in enumerate(sel_cols) if jacobian and
              any(float(jnp.max(jnp.abs(leaf[..., j]))) > 0 for leaf in jax.tree_util.tree_leaves(dparams))]
    known_dirs = [i for i, c in enumerate(columns) if dk_all.shape[1] and np.any(dk_all[:, c] != 0)]
    m_t = tg.shape[1]
    # the directions: the moving parameters' (D_p), then the target directions' and the known
    # values' (D_i); none without a Jacobian
    D_p = len(moving)
    D_i = (D_t + len(known_dirs)) if jacobian else 0
    groups = ch.contact_groups(est, red, pad_x, n)
    size = max(len(g) for _, g in groups)
    sel = np.zeros((D_p, P + 2))
    sel[np.arange(D_p), sel_cols[moving]] = 1.0
    d_p = jax.tree_util.tree_map(lambda leaf: jnp.tensordot(jnp.asarray(sel), jnp.moveaxis(leaf, -1, 0), 1), dparams)
    for x, g_true in groups:
        # every contact point's frames padded to the largest group's count (repeating its
        # first frame; the copies are dropped): one compilation serves them all
        g = np.concatenate([g_true, np.repeat(g_true[:1], size - len(g_true))])
        keep = slice(0, len(g_true))
        rm, spec = red.problems[x]
        res = bt.estimate_batch(rm, spec, solve_params, tg[g], known[g], check=False)
        ok[g_true] = (np.asarray(res.status) == Status.CONVERGED)[keep]
        ng = len(g)
        d_t = np.zeros((D_i, ng, m_t))
        d_k = np.zeros((D_i, ng, known.shape[1]))
        if jacobian:
            d_t[:D_t] = np.moveaxis(T[g], 2, 0)
        for i, j in enumerate(known_dirs if jacobian else ()):
            d_k[D_t + i, :, 0] = dk_all[g, columns[j]]
        lam, mk, dl, dm = _outputs_jvp(rm, spec, params, tg[g], known[g], res, d_p, jnp.asarray(d_t),
                                       jnp.asarray(d_k))
        markers[g_true], force_pred[g_true] = np.asarray(mk)[keep], np.asarray(lam)[keep]
        if not jacobian:
            continue
        col = np.asarray(dm).reshape(D_p + D_i, ng, -1)
        col = (np.concatenate([col, np.asarray(dl)[:, :, None]], 2) if force else col)[:, keep]   # (D, n_g, d)
        dout_dt[g_true] = np.moveaxis(col[D_p:D_p + D_t], 0, 2)
        for i, j in enumerate(moving):
            dout_dp[g_true, :, j] += col[i]
        for i, j in enumerate(known_dirs):
            dout_dp[g_true, :, 2 + j] += col[D_p + D_t + i]
    return markers, force_pred, ok, dout_dt, dout_dp


def evaluate(ctx: Context, phi, nuisance, name: str, jacobian: bool = True, use_camera_targets: bool = False,
             columns=None):
    """The extended chain on session `name`'s frames with a regressor input, at phi (P,) and
    nuisance (log E, log scale). use_camera_targets: the mechanics alone (the camera's shape
    vector as the target, no regressor). columns: the phi columns J is wanted for (default all;
    a fit needs only its free ones, and fewer columns than target components cost fewer
    tangents). Returns an Evaluation (J (n_v, d, len(columns)), N None unless jacobian)."""
    lay, s = ctx.lay, ctx.sessions[name]
    columns = np.arange(lay.size) if columns is None else np.asarray(columns, int)
    rows = s.rows
    phi = jnp.asarray(phi, float)
    nuisance = jnp.asarray(nuisance, float)
    if use_camera_targets:
        tg = nominal_shape_vector(ctx.device, camera_markers(lay, phi, s))[rows]
        dtg = jax.jacfwd(lambda p: nominal_shape_vector(ctx.device, camera_markers(lay, p, s))[rows])(phi)[..., columns] \
            if jacobian else None
    else:
        tg, dtg = targets(ctx, phi, name, jacobian=True, columns=columns) if jacobian else (targets(ctx, phi, name), None)
    cam = camera_markers(lay, phi, s)[rows]
    clamp = lay.get(phi, "clamp_compliance").size > 0
    if clamp:  # the estimator sees the body in its clamped frame: the targets turned back
        theta_of = lambda p: clamp_rotation(ctx, lay, p, s)[rows]
        th = theta_of(phi)
        tg_w, tg = tg, body_targets(ctx.device, tg, th)
        if jacobian:
            dth = jax.jacfwd(theta_of)(phi)[:, columns]                               # (n, C)
            lin = lambda a, b: jax.jvp(lambda t_, h_: body_targets(ctx.device, t_, h_), (tg_w, th), (a, b))[1]
            dtg = jax.vmap(lin, in_axes=(2, 1), out_axes=2)(dtg, dth)
    pressure = ctx.device.has_pressure        # a known, measured actuation
    force = ctx.est.moving_contact            # the chain's contact force against the force sensor
    lo, hi = ctx.device.pressure_range or (0.0, 0.0)
    known = known_pressure(lay, phi, s, lo, hi)[rows][:, None] if pressure else jnp.zeros((len(rows), 0))
    n, K = len(rows), cam.shape[1]
    d = 2 * K + (1 if force else 0)
    P = lay.size
    dk_all = (np.asarray(jax.jacfwd(lambda p: known_pressure(lay, p, s, lo, hi)[rows])(phi)) if pressure and jacobian
              else np.zeros((n, 0)))
    # the chain's target directions: the targets' derivatives along the columns that move them
    # (a marker offset or the tilt moves none: no tangent) where those are fewer than the
    # target's components, else each component (composed below)
    m_t = tg.shape[1]
    dtg = np.asarray(dtg) if jacobian else None
    moved = np.flatnonzero(np.any(dtg != 0, axis=(0, 1))) if jacobian else np.zeros(0, int)
    along_columns = jacobian and len(moved) < m_t
    T = (dtg[..., moved] if along_columns else np.broadcast_to(np.eye(m_t), (n, m_t, m_t))) if jacobian else None
    chain_out = lambda est, red, jac: _chain_outputs(est, red, lay, phi, nuisance, s.pad_x[rows], tg, known, dk_all,
                                                     K, jac, columns, T)
    markers, force_pred, ok, dout_dt, dout_dp = chain_out(ctx.est, ctx.red, jacobian)
    w = lay.get(phi, "discretisation")
    if w.size:  # the blend with the refined mesh's chain: (1 - w) base + w refined
        w = float(w[0])
        m_a, f_a, ok_a, dt_a, dp_a = chain_out(*ctx.alts["discretisation"], jacobian and w != 0.0)
        ok = ok & ok_a
        delta = np.concatenate([(m_a - markers).reshape(n, -1)] + ([(f_a - force_pred)[:, None]] if force else []), 1)
        delta = np.where(ok[:, None], delta, 0.0)
        if w != 0.0:  # (at w = 0 the base's numbers are kept as they are: the null is the base exactly)
            markers = np.where(ok[:, None, None], (1 - w) * markers + w * m_a, markers)
            force_pred = np.where(ok, (1 - w) * force_pred + w * f_a, force_pred)
            if jacobian:
                dout_dt, dout_dp = (1 - w) * dout_dt + w * dt_a, (1 - w) * dout_dp + w * dp_a
        w_col = np.flatnonzero(columns == lay.slices["discretisation"].start)
        if jacobian and w_col.size:
            dout_dp[:, :, 2 + w_col[0]] = delta
    if clamp:  # and the camera sees it turned by theta
        markers_body = jnp.asarray(markers)
        markers = np.asarray(rotate_about_base(ctx.device, markers_body, th))
    meas_m = np.asarray(cam)
    r_m = (markers - meas_m).reshape(n, -1) / idf.MARKER_SCALE
    t_rows, pad_rows = s.t[rows], jnp.asarray(s.pad_x[rows])
    mapped = force and (lay.get(phi, "viscoelastic").size + lay.get(phi, "contact_location").size) > 0
    if mapped:
        elastic = jnp.asarray(_fill_unconverged(force_pred, ok))
        force_pred = np.where(ok, np.asarray(force_model(lay, phi, t_rows, pad_rows, elastic)), np.nan)
    if force:
        F = measured_force(lay, phi, s)[rows]
        r = np.concatenate([r_m, ((force_pred - np.asarray(F)) / idf.FORCE_SCALE)[:, None]], 1)
    else:
        r = r_m
    if not jacobian:
        return Evaluation(r, None, None, ok)
    scale = np.full(d, 1 / idf.MARKER_SCALE)
    if force:
        scale[-1] = 1 / idf.FORCE_SCALE
    if along_columns:
        J = dout_dp[:, :, 2:].copy()
        J[..., moved] += dout_dt
    else:
        J = np.einsum("ndm,nmp->ndp", dout_dt, dtg) + dout_dp[:, :, 2:]
    if mapped:  # the force model acts on every derivative of the elastic force, plus its own
        through = lambda X: np.asarray(force_model(lay, phi, t_rows, pad_rows, jnp.asarray(_fill_unconverged(X, ok))))
        J[:, -1] = through(J[:, -1]) + np.asarray(
            jax.jacfwd(lambda p: force_model(lay, p, t_rows, pad_rows, elastic))(phi))[:, columns]
        dout_dp[:, -1, :2] = through(dout_dp[:, -1, :2])
    if clamp:  # d(turned markers) = R(theta) d(markers) + R(theta + pi/2) (markers - base) dtheta
        c_, s_ = np.cos(np.asarray(th))[:, None, None], np.sin(np.asarray(th))[:, None, None]

        def turn(X):  # vectors (n, 2K, c) as (x, z) pairs, turned by theta
            V = X.reshape(n, K, 2, -1)
            return np.stack([c_ * V[:, :, 0] - s_ * V[:, :, 1], s_ * V[:, :, 0] + c_ * V[:, :, 1]], 2).reshape(X.shape)

        dm_dth = np.nan_to_num(np.asarray(rotate_about_base(ctx.device, markers_body, th + np.pi / 2))
                               - base_point(ctx.device))
        J[:, :2 * K] = turn(J[:, :2 * K]) + dm_dth.reshape(n, 2 * K, 1) * np.asarray(dth)[:, None, :]
        dout_dp[:, :2 * K, :2] = turn(dout_dp[:, :2 * K, :2])
    dcam = np.asarray(jax.jacfwd(lambda p: camera_markers(lay, p, s)[rows])(phi)).reshape(n, 2 * K, P)
    J[:, :2 * K] -= dcam[..., columns]
    if force:
        J[:, -1] -= np.asarray(jax.jacfwd(lambda p: measured_force(lay, p, s)[rows])(phi))[:, columns]
    J *= scale[None, :, None]
    N = dout_dp[:, :, :2] * scale[None, :, None]
    return Evaluation(r, J, N, ok)


# ---------------------------------------------------------------- statistics


def blocks(t, block_s: float = BLOCK_S) -> np.ndarray:
    """Block index (n,) of frames at times t [s]: consecutive BLOCK_S windows."""
    t = np.asarray(t)
    return np.floor((t - t[0]) / block_s).astype(int)


def _project_nuisance(J, N, mask):
    """J (n, d, p) with the nuisance columns N (n, d, q) projected out over the masked frames
    (the efficient score's sensitivities); a nuisance column that is zero is dropped."""
    if N.shape[-1] == 0:
        return J
    Nm = N[mask].reshape(-1, N.shape[-1])
    keep = np.linalg.norm(Nm, axis=0) > 1e-12 * max(1.0, np.linalg.norm(J[mask]))
    if not keep.any():
        return J
    Nk = N[..., keep]
    A = Nm[:, keep]
    B = J[mask].reshape(-1, J.shape[-1])
    coef = np.linalg.lstsq(A, B, rcond=None)[0]
    return J - np.einsum("ndq,qp->ndp", Nk, coef)


class Score(NamedTuple):
    """The score test of one candidate: u (p,) the gradient of 1/2 sum |r|^2 at the current
    model (nuisance projected out), V (p, p) its block variance, the statistic and its p-value
    (block sign-flip randomisation), and the one-step estimate phi_hat with its block-sandwich
    covariance."""

    u: np.ndarray
    V: np.ndarray
    statistic: float
    p_value: float
    phi_hat: np.ndarray
    cov: np.ndarray


MAX_FLIPS = 4096  # sign-flip draws of the score's null distribution (all of them below 13 blocks)


def _studentised(U, signs, one_sided: bool):
    """The statistic of block contributions U (B, p) under sign flips signs (F, B): per parameter
    the score over its block standard deviation; summed squares, or (one-sided: parameters >= 0)
    the summed squares of the parts towards positive parameters (u < 0 lowers the loss; p = 1:
    the signed value itself, which orders the flips alike where it is positive)."""
    scale = np.sqrt(np.sum(U ** 2, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    z = (signs @ U) / scale
    if not one_sided:
        return np.sum(z ** 2, axis=1)
    return -z[:, 0] if z.shape[1] == 1 else np.sum(np.maximum(-z, 0.0) ** 2, axis=1)


def score_test(ev: Evaluation, cols, t, nonnegative: bool, mask, seed: int = 0, extra_nuisance=None) -> Score:
    """Score test of the parameters `cols` (indices into phi) on an evaluation `ev` at the
    current model, nuisance projected out. Frames at 30 Hz are correlated, so the reference
    distribution comes from the BLOCK_S blocks of the frame times t (n_v,): under the null each
    block's contribution to the score is symmetric about zero, and flipping the signs of whole
    blocks gives the statistic's null distribution (exact for symmetric blocks, any p, any
    number of blocks; all 2^B flips up to 12 blocks). nonnegative: one-sided.
    extra_nuisance (n_v, d, q): further nuisance columns for this test."""
    J, r = _screen_design(ev, cols, mask, extra_nuisance)
    U = _per_block(np.einsum("ndp,nd->np", J, r), t)   # (B, p)
    u = U.sum(0)
    V = U.T @ U
    B = len(U)
    signs = _flips(B, seed)
    null = _studentised(U, signs, nonnegative)
    stat = float(_studentised(U, np.ones((1, B)), nonnegative)[0])
    pv = float(np.mean(null >= stat - 1e-12))
    H = np.einsum("ndp,ndq->pq", J, J)
    Hinv = np.linalg.pinv(H, rcond=1e-12)
    return Score(u, V, stat, pv, -Hinv @ u, Hinv @ V @ Hinv)


def _screen_design(ev: Evaluation, cols, mask, extra_nuisance=None):
    """(J (n_v, d, p), r (n_v, d)) of a candidate's test: its sensitivities with the nuisance
    (and extra_nuisance) projected out, both zero outside the masked frames."""
    N = ev.N if extra_nuisance is None else np.concatenate([ev.N, extra_nuisance], -1)
    J = _project_nuisance(ev.J[..., cols], N, mask)
    return np.where(mask[:, None, None], J, 0.0), np.where(mask[:, None], ev.r, 0.0)


def _per_block(x, t) -> np.ndarray:
    """Per-frame values x (n_v, ...) summed per BLOCK_S block of the frame times t (B, ...)."""
    b = blocks(t)
    return np.stack([x[b == k].sum(0) for k in np.unique(b)])


def block_gains(ev: Evaluation, cols, t, nonnegative: bool, mask, extra_nuisance=None) -> np.ndarray:
    """(B,) per BLOCK_S block of the frame times t, the decrease of sum |r|^2 that one
    Gauss-Newton step in the parameters `cols` gives at the current model, with the nuisance
    projected out as in the candidate's screen (the step >= 0 where the parameters cannot go
    negative: they are at their null here): what the candidate explains, block by block."""
    J, r = _screen_design(ev, cols, mask, extra_nuisance)
    A, b = J.reshape(-1, J.shape[-1]), -r.reshape(-1)
    if nonnegative:
        step = lsq_linear(A, b, bounds=(0.0, np.inf), method="bvls").x
    else:
        step = np.linalg.lstsq(A, b, rcond=None)[0]
    after = r + np.einsum("ndp,p->nd", J, step)
    return _per_block(np.sum(r ** 2 - after ** 2, axis=1), t)


def fitted_gains(ev: Evaluation, ev_fitted: Evaluation, mask, t) -> np.ndarray:
    """(B,) per BLOCK_S block of the frame times t, the decrease of sum |r|^2 from the current
    model ev to a fitted one, over the frames of mask both estimate: what the fit explains,
    block by block (`block_gains` is its linearisation at ev, the same for a residual linear in
    the parameters)."""
    m = mask & ev.ok & ev_fitted.ok
    return _per_block(np.sum(np.where(m[:, None], ev.r ** 2 - ev_fitted.r ** 2, 0.0), axis=1), t)


def isolation_p(gains, rival_gains, seed: int = 0) -> float:
    """p-value of "the candidate explains no more of the fit split than the rival": the summed
    block differences of their `block_gains` (B,) against random sign flips of whole blocks. Two
    effects whose signatures overlap (a sensor lag and a rate-independent hysteresis on a
    sinusoidal load) explain the same residual; naming either would be a guess."""
    D = np.asarray(gains, float) - np.asarray(rival_gains, float)
    return float(np.mean(_flips(len(D), seed) @ D >= D.sum() - 1e-12 * np.abs(D).sum()))


def _flips(B: int, seed: int = 0) -> np.ndarray:
    """Sign flips (F, B) of B blocks: all 2^B of them up to MAX_FLIPS, else MAX_FLIPS random ones
    (the first: no flip)."""
    if 2 ** B <= MAX_FLIPS:
        return 1.0 - 2.0 * ((np.arange(2 ** B)[:, None] >> np.arange(B)[None, :]) & 1)
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=(MAX_FLIPS, B))
    signs[0] = 1.0
    return signs


def weighted(ev: Evaluation, sw) -> Evaluation:
    """The evaluation with each residual component scaled by sw (d,): the diagnosis weighs the
    components by the inverse RMS of the base model's fit-split residual (a feasible GLS), so
    that the well-observed markers near the base are not drowned by the tip's larger errors."""
    f = lambda a, extra: None if a is None else a * sw.reshape((1, -1) + (1,) * extra)
    return Evaluation(f(ev.r, 0), f(ev.J, 1), f(ev.N, 1), ev.ok)


def mean_square(ev: Evaluation, mask) -> float:
    """The gap: mean over the masked frames and residual components of r^2 [-]."""
    return float(np.mean(ev.r[mask] ** 2))


# ---------------------------------------------------------------- fitting and selection


def fit(evaluate_fn, phi0, nuisance0, free_cols, nonneg_cols, name: str, mask, fit_nuisance: bool):
    """Gauss-Newton (Levenberg-damped) on the parameters free_cols of phi, and the nuisance if
    fit_nuisance, minimising 1/2 sum |r|^2 over the masked frames of session `name`;
    nonneg_cols are clipped at 0. evaluate_fn(phi, nuisance, name, jacobian=, columns=) ->
    Evaluation (e.g. `evaluate` bound to a context, weighted). Returns (phi, nuisance, the last
    Evaluation), that Evaluation's J over free_cols alone.

    A trial point is compared with the current one on the frames both estimate, and may leave
    at most MAX_LOST of the masked frames unestimated in all: a frame whose targets the body
    cannot reach under the trial (e.g. shape targets shifted by large marker offsets) is not
    an estimate, and refusing every step that loses one stalled the fit at its start (0.6 mm
    offsets, 92 of 577 frames lost at the first full step, fitted as 2e-7 m)."""
    phi, nu = np.array(phi0, float), np.array(nuisance0, float)
    ev = evaluate_fn(phi, nu, name, columns=free_cols)
    damp = 1e-3
    for it in range(FIT_ITERS):
        m = mask & ev.ok
        A = ev.J[m]
        if fit_nuisance:
            A = np.concatenate([A, ev.N[m]], -1)
        A = A.reshape(-1, A.shape[-1])
        b = -ev.r[m].reshape(-1)
        D = np.sum(A ** 2, 0) + 1e-30
        # the step's bounds keep the non-negative parameters >= 0: a bounded least squares, not a
        # clipped free step (clipping one of several correlated weights stalled the hysteresis'
        # fit at its widest play: 13 % held-out reduction alone, 43 % with the time offset)
        low = np.full(A.shape[1], -np.inf)
        low[:len(free_cols)] = np.where(np.isin(free_cols, nonneg_cols), -phi[free_cols], -np.inf)
        while True:  # trial points without their Jacobian: only an accepted one needs it
            step = _damped_bounded_step(A, b, damp * D, low)
            # a step whose linear model gains less than the convergence test's share cannot pass
            # it: more damping only shrinks it (on a recording without a time offset its fit
            # tried 11 ever-smaller steps, 10 s each, then stopped where it began)
            if np.sum(b ** 2) - np.sum((b - A @ step) ** 2) < 1e-6 * np.sum(b ** 2):
                c_trial, c_here = np.inf, 0.0
                break
            trial, trial_nu = phi.copy(), nu.copy()
            trial[free_cols] += step[:len(free_cols)]
            trial[nonneg_cols] = np.maximum(trial[nonneg_cols], 0.0)   # rounding at the bound
            if fit_nuisance:
                trial_nu += step[len(free_cols):]
            ev_t = evaluate_fn(trial, trial_nu, name, jacobian=False)
            both = m & ev_t.ok
            kept = (mask & ~ev_t.ok).sum() <= MAX_LOST * mask.sum() and both.any()
            c_trial = float(np.mean(ev_t.r[both] ** 2)) if kept else np.inf
            c_here = float(np.mean(ev.r[both] ** 2)) if kept else 0.0
            if c_trial <= c_here or damp > 1e6:
                break
            damp *= 10
        if c_trial > c_here:
            break
        converged = c_here - c_trial < 1e-6 * c_here
        phi, nu, damp = trial, trial_nu, max(damp / 10, 1e-6)
        ev = evaluate_fn(phi, nu, name, columns=free_cols)
        if converged:
            break
    return phi, nu, ev


def _damped_bounded_step(A, b, damping, low):
    """argmin_s |A s - b|^2 + sum_i damping_i s_i^2 subject to s >= low (A (m, p), b (m,),
    damping (p,), low (p,) with -inf where unbounded): the Levenberg step within the bounds."""
    if np.all(np.isneginf(low)):
        return np.linalg.solve(A.T @ A + np.diag(damping), A.T @ b)
    aug = np.concatenate([A, np.diag(np.sqrt(damping))])
    return lsq_linear(aug, np.concatenate([b, np.zeros(len(damping))]), bounds=(low, np.inf), method="bvls").x


CHAIN, MECHANICS = "chain", "mechanics"   # the paths: the whole chain, or the camera's shape as the target


@dataclass
class Finding:
    """One candidate's outcome (see `diagnose`)."""

    effect: str
    verdict: str
    p_value: float
    statistic: float
    gap_reduction_pct: float | None
    params: dict
    note: str = ""
    path: str = CHAIN


def _seen(J, mask) -> np.ndarray:
    """(p,) which of a candidate's parameters move the residual at all on its path (J (n, d, p)
    over the masked frames): e.g. the sensor's time offset on the mechanics path does not."""
    return np.abs(J[mask]).reshape(-1, J.shape[-1]).max(axis=0, initial=0.0) > 0


def _param_report(cand: Candidate, values, cov, seen=None) -> dict:
    """{parameter: value, 95 % interval, unit} of the parameters `seen` (all by default); one
    its path does not see has no estimate, and is left out rather than reported as 0 +- 0."""
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    seen = np.ones(len(cand.params), bool) if seen is None else seen
    return {n: {"value": float(v), "ci95": [float(v - 1.96 * e), float(v + 1.96 * e)], "unit": u}
            for n, v, e, u, k in zip(cand.params, values, se, cand.units, seen) if k}


def _inside_relevance(cand: Candidate, values, cov) -> bool:
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    rel = np.asarray(cand.relevance)
    return bool(np.all(np.maximum(np.abs(values - 1.96 * se), np.abs(values + 1.96 * se)) < rel))


def _columns(lay: Layout):
    """({candidate: its columns of phi}, the columns of non-negative parameters)."""
    cols = {c.name: np.arange(lay.slices[c.name].start, lay.slices[c.name].stop) for c in lay.cands}
    nonneg = np.concatenate([cols[c.name] for c in lay.cands if c.nonnegative] or [np.zeros(0, int)]).astype(int)
    return cols, nonneg


def path_of(ctx: Context, cand: Candidate) -> str:
    """The path a candidate is tested on (Candidate: mechanical effects where a force is recorded)."""
    return MECHANICS if cand.mechanical and ctx.est.moving_contact and ctx.sessions["val"].force.size else CHAIN


class NotEstimated(RuntimeError):
    """The calibrated base model estimates too few frames of a split to diagnose it."""


def _estimated(ev: Evaluation, name: str, path: str) -> Evaluation:
    """ev, if the base model estimated at least MIN_ESTIMATED of session `name`'s frames."""
    if ev.ok.mean() < MIN_ESTIMATED:
        raise NotEstimated(
            f"the calibrated model ({path} path) estimates {int(ev.ok.sum())} of {len(ev.ok)} frames of session "
            f"'{name}' (at least {MIN_ESTIMATED:.0%} needed): its targets are shapes the reduced estimator cannot "
            f"reach. The calibration does not describe this recording (e.g. markers far from where the device "
            f"file puts them, another body): nothing can be ranked against it.")
    return ev


def _base(ctx: Context, fit_split: str, held_out: str, path: str = CHAIN):
    """The base model's (phi, nuisance, weights sw, weighted evaluate_fn, fit-split evaluation
    with Jacobians, held-out evaluation) on `path`; sw from the base fit-split residual
    (`weighted`)."""
    phi, nu = np.zeros(ctx.lay.size), np.asarray(ctx.nuisance0, float)
    camera = path == MECHANICS
    ev_fit = _estimated(evaluate(ctx, phi, nu, fit_split, use_camera_targets=camera), fit_split, path)
    sw = 1.0 / np.sqrt(np.mean(ev_fit.r[ev_fit.ok] ** 2, axis=0))
    ev_of = lambda *a, **k: weighted(evaluate(ctx, *a, use_camera_targets=camera, **k), sw)
    ev_out = _estimated(ev_of(phi, nu, held_out, jacobian=False), held_out, path)
    return phi, nu, sw, ev_of, weighted(ev_fit, sw), ev_out


def reduction_with(ctx: Context, names, fit_split: str = "val", held_out: str = "test") -> tuple[float, np.ndarray]:
    """(held-out reduction of the weighted gap [-] on the first effect's path, fitted phi) when
    the effects `names` are fitted together from the base model -- the validation's "what the
    true effect would give"."""
    cols, nonneg = _columns(ctx.lay)
    cands = {c.name: c for c in ctx.lay.cands}
    path = path_of(ctx, cands[names[0]])
    phi, nu, _, ev_of, ev_fit, ev_out = _base(ctx, fit_split, held_out, path)
    free = np.concatenate([cols[n] for n in names])
    phi, nu, _ = fit(ev_of, phi, nu, free, np.intersect1d(free, nonneg), fit_split, ev_fit.ok, bool(ctx.device.material.identify))
    ev_o = ev_of(phi, nu, held_out, jacobian=False)
    m = ev_out.ok & ev_o.ok
    return float(1.0 - np.mean(ev_o.r[m] ** 2) / np.mean(ev_out.r[m] ** 2)), phi


def diagnose(ctx: Context, fit_split: str = "val", held_out: str = "test", progress=None) -> dict:
    """The diagnosis of a calibrated chain: screen every candidate on the fit split, fit and
    score the passing ones on the held-out split, select forward (module docstring), each
    candidate on its path (`path_of`). Returns a dict: ranking (list of {effect, verdict,
    gap_reduction_pct, params, p_value, statistic, path}), selected (the present effects),
    gap_base / gap_final (held-out mean squared residual [-] of the chain path), paths (each
    path's gap_base, gap_final, weights and frames), frames, untested, and the phi/nuisance of
    the final model."""
    say = progress or (lambda msg: None)
    lay = ctx.lay
    cols, nonneg = _columns(lay)
    fit_nuisance = bool(ctx.device.material.identify)  # the calibration identified log E, log s
    t_fit = np.asarray(ctx.sessions[fit_split].t)[ctx.sessions[fit_split].rows]
    on = {c.name: path_of(ctx, c) for c in lay.cands}
    st = {}   # per path: ev_of, sw, masks, the current fit / held-out evaluations, gaps
    for path in [CHAIN] + ([MECHANICS] if MECHANICS in on.values() else []):
        say(f"evaluating the base model ({path} path)")
        phi, nu, sw, ev_of, ev_fit, ev_out = _base(ctx, fit_split, held_out, path)
        st[path] = dict(ev_of=ev_of, sw=sw, mask_fit=ev_fit.ok.copy(), mask_out=ev_out.ok.copy(), ev_fit=ev_fit,
                        ev_out=ev_out, gap_base=mean_square(ev_out, ev_out.ok), gap=mean_square(ev_out, ev_out.ok),
                        shape_error=_load_proportional(ctx.sessions[fit_split], sw))
    findings: dict[str, Finding] = {}
    selected: list[str] = []
    level = ALPHA / len(lay.cands)
    tried: set[str] = set()  # passed a screen, then failed the held-out check: not fitted again
    while len(selected) < MAX_EFFECTS:
        remaining = [c for c in lay.cands if c.name not in selected and c.name not in tried]
        screens, gains = {}, {}
        for c in [c for c in lay.cands if c.name not in selected]:   # the tried ones are still rivals
            P = st[on[c.name]]
            # the effects already named are fitted: their parameters are nuisance of the next
            # screens (a fit stopped short of its optimum, at the frames it may lose, would
            # otherwise pass every candidate that correlates with what it left)
            extra = ([P["shape_error"]] if c.present_at_rest else []) + [P["ev_fit"].J[..., cols[n]] for n in selected]
            extra = np.concatenate(extra, -1) if extra else None
            gains[c.name] = block_gains(P["ev_fit"], cols[c.name], t_fit, c.nonnegative, P["mask_fit"], extra)
            if c.name in tried:
                continue
            sc = score_test(P["ev_fit"], cols[c.name], t_fit, c.nonnegative, P["mask_fit"], extra_nuisance=extra)
            screens[c.name] = sc
            verdict = "absent" if _inside_relevance(c, sc.phi_hat, sc.cov) else "not_detectable"
            findings[c.name] = Finding(c.name, verdict, sc.p_value, sc.statistic, None,
                                       _param_report(c, sc.phi_hat, sc.cov, _seen(P["ev_fit"].J[..., cols[c.name]],
                                                                                 P["mask_fit"])),
                                       "screened, not fitted", on[c.name])
        passing = sorted((screens[c.name].p_value, c.name) for c in remaining if screens[c.name].p_value < level)
        say(f"screen: {len(passing)} of {len(remaining)} candidates pass at p < {level:.3g}")
        # what a candidate's fit explains is counted beyond the refit of the current model alone (the
        # named effects and the nuisance, on the fit split): with log E and log s free, that refit
        # alone gave 87 % of the 1x force bias' fitted gain, which a rival's one-step gain (the
        # nuisance projected out) lacks, and isolated it wrongly (CHANGELOG, session 26)
        refit = {}
        for path in {on[name] for _, name in passing}:
            P = st[path]
            if fit_nuisance:
                sel = np.concatenate([cols[n] for n in selected]).astype(int) if selected else np.zeros(0, int)
                refit[path] = fit(P["ev_of"], phi, nu, sel, np.intersect1d(sel, nonneg), fit_split, P["mask_fit"],
                                  True)[2]
            else:   # nothing to refit: the base, or the last round's fit on the fit split
                refit[path] = P["ev_fit"]
        fits = []
        for pv, name in passing:
            P = st[on[name]]
            free = np.concatenate([cols[n] for n in selected + [name]])
            say(f"fitting {name} (with {selected or 'nothing else'}) on the {on[name]} path")
            phi_c, nu_c, ev_c = fit(P["ev_of"], phi, nu, free, np.intersect1d(free, nonneg), fit_split,
                                    P["mask_fit"], fit_nuisance)
            m = P["mask_fit"] & ev_c.ok
            gain = 1.0 - np.mean(ev_c.r[m] ** 2) / np.mean(P["ev_fit"].r[m] ** 2)
            fits.append((gain, pv, name, phi_c, nu_c, ev_c))
            # its isolation compares what the fit explains: the one-step gain at the null understates
            # a shift large enough to be nonlinear (a 200 ms lag of the finger's force), and a rival
            # linear in its parameter then looked as good as the cause (CHANGELOG, session 26)
            gains[name] = fitted_gains(refit[on[name]], ev_c, P["mask_fit"], t_fit)
        # strongest first by the fit split's loss reduction: with 10 blocks the screen's p-values
        # saturate (1/1024-2/1024) and do not rank; the held-out split still decides each verdict
        added = False
        for _, pv, name, phi_c, nu_c, ev_c in sorted(fits, key=lambda f: -f[0]):
            c = next(c for c in lay.cands if c.name == name)
            P = st[on[name]]
            ev_o = P["ev_of"](phi_c, nu_c, held_out, jacobian=False)
            m = P["mask_out"] & ev_o.ok
            g_new, g_cur = float(np.mean(ev_o.r[m] ** 2)), float(np.mean(P["ev_out"].r[m] ** 2))
            reduction = 1.0 - g_new / g_cur
            k = ev_c.J.shape[-1]   # the fit's J: the selected effects' columns, then this one's
            own = np.arange(k - len(cols[name]), k)
            sc_c = score_test(ev_c, own, t_fit, False, P["mask_fit"] & ev_c.ok)
            # the interval of the fitted value: the sandwich at the fit (its u is ~0 there)
            params = _param_report(c, phi_c[cols[name]], sc_c.cov, _seen(ev_c.J[..., own], P["mask_fit"] & ev_c.ok))
            lost = int((~ev_o.ok & P["mask_out"]).sum())  # frames the extended model no longer estimates
            se = np.sqrt(np.maximum(np.diag(sc_c.cov), 0.0))
            excludes_null = bool(np.any(np.abs(phi_c[cols[name]]) > 1.96 * se))
            # isolated: it explains significantly more of the fit split than each rival on its path
            rivals = {k: isolation_p(gains[name], gains[k]) for k in gains if k != name and on[k] == on[name]}
            confused = sorted(k for k, pk in rivals.items() if pk >= ALPHA)
            holds = reduction >= MIN_REDUCTION and lost <= MAX_LOST * P["mask_out"].sum() and excludes_null
            if holds and not confused:
                findings[name] = Finding(name, "present", pv, screens[name].statistic, 100 * reduction, params,
                                         f"held-out gap {g_cur:.4g} -> {g_new:.4g} on the {on[name]} path "
                                         f"({lost} frames not estimated)", on[name])
                selected.append(name)
                phi, nu = phi_c, nu_c
                # the next screens need every column at the fit (the fit's own had its free ones)
                P["ev_fit"], P["ev_out"] = P["ev_of"](phi, nu, fit_split), ev_o
                added = True
                break
            tried.add(name)
            verdict = "absent" if _inside_relevance(c, phi_c[cols[name]], sc_c.cov) else "not_detectable"
            if holds:   # there, but not told from a rival: not detectable as itself
                verdict = "not_detectable"
            findings[name] = Finding(name, verdict, pv, screens[name].statistic, 100 * reduction, params,
                                     f"passed the screen; held-out gap {g_cur:.4g} -> {g_new:.4g} on the {on[name]} "
                                     f"path (need {100 * MIN_REDUCTION:.0f} % less), {lost} frames not estimated, "
                                     f"fitted interval {'excludes' if excludes_null else 'includes'} zero"
                                     + (f", not isolated from {', '.join(f'{k} (p {rivals[k]:.2g})' for k in confused)}"
                                        if confused else ""), on[name])
        if not added:
            break
        for path, P in st.items():  # the named effect is in the model on every path
            if path != on[selected[-1]]:
                P["ev_fit"] = P["ev_of"](phi, nu, fit_split)
                P["ev_out"] = P["ev_of"](phi, nu, held_out, jacobian=False)
            P["gap"] = mean_square(P["ev_out"], P["mask_out"] & P["ev_out"].ok)
            # a frame the extended model no longer estimates has no residual to screen
            P["mask_fit"] = P["mask_fit"] & P["ev_fit"].ok
    order = {"present": 0, "not_detectable": 1, "absent": 2}
    ranking = sorted(findings.values(), key=lambda f: (order[f.verdict],
                                                       selected.index(f.effect) if f.effect in selected else 0,
                                                       f.p_value))
    chain = st[CHAIN]
    return {"ranking": [dataclasses.asdict(f) for f in ranking], "selected": selected, "weights": chain["sw"],
            "gap_base": chain["gap_base"], "gap_final": chain["gap"],
            "paths": {k: {"gap_base": P["gap_base"], "gap_final": P["gap"], "weights": np.asarray(P["sw"]).tolist(),
                          "frames": {"fit": int(P["mask_fit"].sum()), "held_out": int(P["mask_out"].sum())}}
                      for k, P in st.items()},
            "frames": {"fit": int(chain["mask_fit"].sum()), "held_out": int(chain["mask_out"].sum())},
            "untested": untested(lay), "screen_level": level, "phi": phi, "nuisance": nu}


# ---------------------------------------------------------------- where


def _load_proportional(s: Session, sw) -> np.ndarray:
    """(n_v, d, d k): per residual component (weighted by sw (d,) as r is), a term proportional
    to each of the k loads that vanish at rest -- the deflection and, where recorded, the chamber
    pressure. A model-form error vanishes with its load, a constant offset does not: the screen
    of a present-at-rest effect projects these out. The pressure column matters where a session
    never returns to zero pressure (the finger's stay above ~3 kPa): there a pressure-response
    error of the model is nearly constant and would pass for an offset."""
    loads = [_deflection(s, s.rows)]
    if s.pressure.size:
        loads.append(np.interp(np.asarray(s.t)[s.rows], np.asarray(s.pressure_t), np.asarray(s.pressure)))
    return np.concatenate([v[:, None, None] * np.diag(sw)[None] for v in loads], -1)


def _deflection(s: Session, rows):
    m = np.asarray(s.markers)[rows]
    rest = np.median(m[:10], axis=0) if len(m) >= 10 else m[0]
    return np.linalg.norm(m - rest, axis=-1).max(axis=1)


def _outside_training_range(ctx: Context, s: Session) -> np.ndarray:
    """(n_v,) frames of session s with a regressor input whose readings leave, in any segment,
    the range the regressor was trained on (its training sessions' readings at phi = 0)."""
    phi0 = jnp.zeros(ctx.lay.size)
    seen = np.concatenate([np.log(np.asarray(readings(ctx.lay, phi0, ctx.sessions[n], ctx.spread)))
                           for n in ("train", "sweep") if n in ctx.sessions])
    x = np.log(np.asarray(readings(ctx.lay, phi0, s, ctx.spread)))[s.rows]
    return np.any((x < seen.min(0)) | (x > seen.max(0)), axis=1)


def slices(ctx: Context, name: str) -> dict:
    """Named boolean frame masks of session `name`'s frames with a regressor input: phase
    (loading / unloading by the sign of the deflection's rate), rate terciles, time thirds,
    zero load, (where recorded) pressure and force terciles, and coverage: inside or outside
    the readings' training range (there the regressor extrapolates: a gap that gathers there is
    the training data's reach, not an unmodelled effect)."""
    s = ctx.sessions[name]
    rows = s.rows
    t = np.asarray(s.t)[rows]
    defl = _deflection(s, rows)
    rate = np.gradient(defl, t)
    out = {"phase": {"loading": rate > 0, "unloading": rate <= 0}}
    q = np.quantile(np.abs(rate), [1 / 3, 2 / 3])
    out["rate"] = {"slow": np.abs(rate) <= q[0], "medium": (np.abs(rate) > q[0]) & (np.abs(rate) <= q[1]),
                   "fast": np.abs(rate) > q[1]}
    edges = np.linspace(t[0], t[-1], 4)
    third = np.minimum(np.searchsorted(edges, t, side="right") - 1, 2)   # a frame on an edge: the later third
    out["time"] = {f"{a - t[0]:.0f}-{b - t[0]:.0f} s": third == k for k, (a, b) in enumerate(zip(edges[:-1], edges[1:]))}
    if ctx.est.moving_contact:
        F = np.interp(t, np.asarray(s.force_t), np.asarray(s.force)) if s.force.size else np.zeros_like(t)
        zero = F <= idf.CONTACT_N
        p = np.interp(t, np.asarray(s.pressure_t), np.asarray(s.pressure)) if s.pressure.size else np.zeros_like(t)
        qp = np.quantile(p, [1 / 3, 2 / 3])
        out["pressure"] = {"low": p <= qp[0], "mid": (p > qp[0]) & (p <= qp[1]), "high": p > qp[1]}
        qf = np.quantile(F[~zero], [1 / 3, 2 / 3]) if (~zero).sum() > 3 else [0.0, 0.0]
        out["force"] = {"zero": zero, "low": ~zero & (F <= qf[0]), "mid": ~zero & (F > qf[0]) & (F <= qf[1]),
                        "high": ~zero & (F > qf[1])}
    else:
        zero = defl <= 0.1 * defl.max()
    out["load"] = {"zero load": zero, "loaded": ~zero}
    outside = _outside_training_range(ctx, s)
    out["coverage"] = {"inside training range": ~outside, "outside training range": outside}
    return out


def coverage_note(where_base: dict) -> str | None:
    """A sentence when more than COVERAGE_SHARE of the held-out gap (`where`'s base shares) lies on
    frames outside the readings' training range, else None. There the regressor extrapolates: no
    candidate of the model's physics is what the gap asks for, more varied training motions are
    (strip lab seed 2: 94 % of its gap on 16 % of its frames, 3.5x the other no-effect runs')."""
    out = where_base["coverage"]["outside training range"]
    if out["share"] <= COVERAGE_SHARE:
        return None
    return (f"{100 * out['share']:.0f} % of the held-out gap [90 % interval {100 * out['ci90'][0]:.0f}-"
            f"{100 * out['ci90'][1]:.0f} %] lies on the {100 * out['frames']:.0f} % of its frames whose readings are "
            f"outside the training range: there the regressor extrapolates. That part of the gap is the training "
            f"data's reach, not an unmodelled effect: calibrate on motions that cover the held-out ones.")


def where(ctx: Context, ev: Evaluation, mask, name: str, ev_mech: Evaluation | None = None, seed: int = 0) -> dict:
    """Shares of the held-out gap (sum of r^2 over the masked frames) per slice, with 90 %
    block-bootstrap intervals: {"body": per marker, "<dimension>": {slice: {...}}, "path"}. Each
    entry: share (of the total), frames (fraction of frames), excess (share / frames)."""
    s = ctx.sessions[name]
    t = np.asarray(s.t)[s.rows]
    b = blocks(t)
    ids = np.unique(b[mask])
    rng = np.random.default_rng(seed)
    draws = [np.concatenate([np.flatnonzero((b == k) & mask) for k in rng.choice(ids, len(ids))])
             for _ in range(N_BOOT)]
    e2 = ev.r ** 2
    K = ctx.sessions[name].markers.shape[1]
    per_marker = e2[:, :2 * K].reshape(len(e2), K, 2).sum(-1)     # (n, K)
    total_frame = e2.sum(1)

    def entry(num_fn, frac_fn):
        full = np.flatnonzero(mask)
        share = num_fn(full)
        boot = np.array([num_fn(d) for d in draws])
        frac = frac_fn(full)
        return {"share": float(share), "ci90": [float(np.quantile(boot, 0.05)), float(np.quantile(boot, 0.95))],
                "frames": float(frac), "excess": float(share / frac) if frac > 0 else None}

    out = {"body": [entry(lambda i, k=k: per_marker[i, k].sum() / total_frame[i].sum(), lambda i: 1.0)
                    for k in range(K)]}
    if ev.r.shape[1] > 2 * K:  # the contact force's residual
        out["force_share"] = entry(lambda i: e2[i, -1].sum() / total_frame[i].sum(), lambda i: 1.0)
    for dim, groups in slices(ctx, name).items():
        out[dim] = {g: entry(lambda i, m=m: total_frame[i][m[i]].sum() / total_frame[i].sum(), lambda i, m=m: m[i].mean())
                    for g, m in groups.items()}
    if ev_mech is not None:
        both = mask & ev_mech.ok
        mech = float(np.mean(ev_mech.r[both] ** 2) / np.mean(ev.r[both] ** 2))
        out["path"] = {"mechanics_over_total": mech, "sensor_path": float(max(0.0, 1.0 - mech))}
    return out
