"""Staged and joint identification of E, the force scale factor and the sensor regressor.

Staged (the paper's procedure, the baseline):
1. the regressor on nominal shape vectors (camera markers -> sensor-point readouts) of every
   camera frame of the training sessions (and the finger's sweeps);
2. the finger's E from the pressure sweeps: Gauss-Newton on log E of the forward model's
   markers at the measured pressures against the camera (pressure is known, so E is identified;
   the scale factor cancels in pressure-only shapes);
3. the scale factor s on the validation set (arm at known points): the estimated force is
   exactly proportional to s at fixed shape targets (s multiplies the body stiffness and the
   pressure together), so s* = sum F_hat F / sum F_hat^2 over frames in contact.

Joint: one optax (adam) loop over theta = {"model": ModelParams(log_E, log_scale),
"regressor": weights} from the staged solution, each step on a minibatch of frames, with the
losses each recording can inform: the regressor's shape targets on every training frame; the
sweeps' markers through the forward model (E); on the validation arm frames (known contact
point, measured force) the force and all markers (beyond the sensor too) through the full
chain -- regressor, estimator, equilibrium -- by implicit differentiation. Hand pushes (unknown
point and force) inform only the regressor. The validation session alternates 2 s blocks
between the loss and a selection score; the fit returns the best-scored theta (the start
included). The strip has no force data and gravity off, so its E and scale trade off exactly
(tested) and are held at their nominal values; all its recordings are hand pushes, so its joint
fit has only the regressor's targets and cannot add information to the staged one.

The joint fit checkpoints every few steps (atomically, a data-only .npz with a checksum; see
`write_checkpoint`) and resumes from the checkpoint to the same result, in a new process too.

No confident wrong answers: every fit refuses non-finite inputs and losses with a FitError that
names the session and frames; frames whose estimate is not Status.CONVERGED are left out of the
joint loss (counted) and count as failed in every score (`frame_errors`).
"""
from __future__ import annotations

import dataclasses
from functools import partial
import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from fem_jax import devices as dv
from fem_jax import inverse as inv
from fem_jax.files import atomic_write
from fem_jax.model import effector_positions, full_displacement
from fem_jax.solver import equilibrium

from . import chain as ch
from . import regressors as rg
from .dataset import load_dataset
from .frames import Frames, aligned_frames, base_point, nominal_shape_vector

WINDOW = 5  # the strip CNN's input: the last 5 resistance vectors
MARKER_SCALE = 1e-3  # [m] marker errors are measured in mm in the losses
FORCE_SCALE = 0.5  # [N] force errors in units of 0.5 N
CONTACT_N = 0.05  # [N] a frame is in contact when the measured force exceeds this (issue 5)
FORCE_RANGE = 5.0  # [N] force errors are scored relative to this range (issue 5)
FAILED_PCT = 100.0  # [%] the error a frame whose estimate failed counts as, in every score


class FitError(ValueError):
    """A fit that refuses to go on: non-finite data or losses, or no frame estimated. The
    message names the fit, the session and the frames (indices into the session's frames)."""


def _require_finite(fit: str, session: str, frames, *arrays) -> None:
    """FitError naming the frames (frames (n,), indices into the session) at which any of
    `arrays` (each (n, ...), aligned with frames) is non-finite."""
    bad = rg.nonfinite_samples(*arrays)
    if len(bad):
        raise FitError(f"{fit}: non-finite values in session {session!r} at frames "
                       f"{rg.listed(np.asarray(frames)[bad])}")


def _status_names(status) -> list[str]:
    return [inv.Status(int(s)).name for s in status]


@dataclass
class RigData:
    """A dataset prepared for identification (never its truth file): frames per session,
    nominal shape vectors Y (n, m), regressor inputs X, and `valid` the frames that have a
    regressor input (the strip's first WINDOW - 1 frames have no full window); `recordings`
    the loaded sessions (their streams at their own rates, for models of the streams' clocks)."""

    device: dv.Device
    frames: dict
    Y: dict
    X: dict
    valid: dict
    recordings: dict = dataclasses.field(default_factory=dict)

    @property
    def rig(self) -> str:
        return self.device.id


def prepare(path, device: dv.Device | None = None) -> RigData:
    """A dataset prepared for identification; device: the Device the recordings are of
    (default: the shipped device the dataset names). FitError if the dataset names another."""
    d = load_dataset(path)
    dev = device or dv.load(d.device)
    if dev.id != d.device:
        raise FitError(f"{path}: the dataset records device {d.device!r}, not {dev.id!r} ({dev.path})")
    frames, Y, X, valid = {}, {}, {}, {}
    for s, rec in d.recordings.items():
        if ("pressure" in rec.streams) != dev.has_pressure:
            raise FitError(f"{rec.path}: device {dev.id!r} ({dev.path}) {'has' if dev.has_pressure else 'has no'} a "
                           f"chamber pressure, but the recording {'lacks' if dev.has_pressure else 'has'} a pressure stream")
        f = aligned_frames(rec, d.camera, dev)
        frames[s] = f
        Y[s] = nominal_shape_vector(dev, f.markers)
        X[s] = regressor_inputs(dev, f.resistance)
        valid[s] = np.arange(len(f.t) - len(X[s]), len(f.t))
    return RigData(dev, frames, Y, X, valid, dict(d.recordings))


def regressor_inputs(device: dv.Device, resistance) -> np.ndarray:
    """The regressor's inputs from resistances (n, n_seg) [ohm] (numpy or JAX, traceable):
    "cnn_window", each frame's last WINDOW frames (n - WINDOW + 1, WINDOW, n_seg), the first
    WINDOW - 1 frames having none; "mlp", the resistances themselves."""
    return rg.windows(resistance, WINDOW) if device.readout["regressor"] == "cnn_window" else resistance


def init_regressor(device: dv.Device, key, n_seg: int, n_out: int, norm=None, members: int = 1):
    """A fresh regressor of the device's kind (readout.regressor: "cnn_window", the strip's CNN
    over the last WINDOW frames; "mlp", the finger's per-frame MLP); members > 1: an Ensemble of
    that many, initialised from keys split from `key`."""
    def one(k):
        if device.readout["regressor"] == "cnn_window":
            return rg.init_strip_cnn(k, n_seg=n_seg, window=WINDOW, n_out=n_out, norm=norm)
        return rg.init_finger_mlp(k, n_seg=n_seg, n_out=n_out, norm=norm)
    return one(key) if members == 1 else rg.ensemble([one(k) for k in jax.random.split(key, members)])


def regressor_targets(params, data: RigData, session: str) -> np.ndarray:
    """Regressor outputs (n_valid, m) for a session's valid frames."""
    return np.asarray(rg.apply(params, jnp.asarray(data.X[session])))


def training_set(data: RigData):
    """The regressor's training samples: inputs x (n, ...) [ohm] and nominal shape vectors y
    (n, m) of the valid frames of the training sessions (and the finger's sweeps); FitError
    naming the session and frames where either is non-finite."""
    sessions = ["train"] + (["sweep"] if "sweep" in data.frames else [])
    for s in sessions:  # row r of X[s] belongs to frame valid[s][r] (windows end at their frame)
        _require_finite("regressor training set", s, data.valid[s], data.X[s], data.Y[s][data.valid[s]])
    x = np.concatenate([data.X[s] for s in sessions])
    y = np.concatenate([data.Y[s][data.valid[s]] for s in sessions])
    return x, y


# Members of the regressor ensemble. On the strip's no-effect recording the validation
# session's shape error of one CNN spans 0.0080-0.0133 rad over four training keys, and a
# key's draw moved the diagnosis' held-out gap as much as the effects it looks for; the mean of
# four has 0.0086, and training costs four times 5 s.
REGRESSOR_MEMBERS = 4


def fit_regressor(data: RigData, key, steps: int = 3000, lr: float = 2e-3, batch: int = 64,
                  members: int = REGRESSOR_MEMBERS):
    """Stage 1: the regressor (an Ensemble of `members`, or one network for 1) on nominal shape
    vectors of the training frames. Returns (params, loss history (steps,)); FitError on
    non-finite training frames (named)."""
    x, y = training_set(data)
    k_init, k_fit = jax.random.split(key)
    params = init_regressor(data.device, k_init, x.shape[-1], y.shape[1], norm=rg.fit_normalisation(x, y),
                            members=members)
    return rg.fit(params, x, y, steps, lr, min(batch, len(x)), k_fit)


# ---------------------------------------------------------------- E from the pressure sweeps


def sweep_frames(data: RigData, n: int = 12) -> np.ndarray:
    """Indices of n sweep frames spread over the upper 70 % of the pressure range (informative)."""
    p = data.frames["sweep"].pressure
    idx = np.flatnonzero(p > 0.3 * p.max())
    return idx[np.linspace(0, len(idx) - 1, n).astype(int)]


def fit_E_sweeps(est: ch.Estimator, data: RigData, E0: float, iters: int = 6, n_frames: int = 12,
                 red: ch.ReducedChain | None = None) -> dict:
    """Stage 2 (finger): Gauss-Newton on log E of the forward markers at the measured sweep
    pressures against the camera markers (red: the reduced chain's forward model). Returns E
    [Pa], the marker RMS [m] per iteration."""
    f = data.frames["sweep"]
    # every pressure: the frame choice depends on them (a NaN hides in p.max())
    _require_finite("fit_E_sweeps", "sweep", np.arange(len(f.pressure)), f.pressure)
    idx = sweep_frames(data, n_frames)
    _require_finite("fit_E_sweeps", "sweep", idx, f.markers[idx])
    logE = float(np.log(E0))
    u = [None] * len(idx)
    hist = []
    for _ in range(iters):
        r, J = [], []
        for j, k in enumerate(idx):
            def fwd(le):
                m, res = ch.forward_markers(est, ch.ModelParams(le, jnp.asarray(0.0)), f.pressure[k], u[j], red)
                return m, res.u
            (m, u_new), (dm, _) = jax.jvp(fwd, (jnp.asarray(logE),), (jnp.asarray(1.0),))
            u[j] = u_new
            r.append(np.asarray(m - f.markers[k]).ravel())
            J.append(np.asarray(dm).ravel())
        bad = rg.nonfinite_samples(r, J)  # the inputs are finite: a forward solve failed
        if len(bad):
            raise FitError(f"fit_E_sweeps: non-finite forward markers at E = {np.exp(logE):.6g} Pa in session "
                           f"'sweep' at frames {rg.listed(idx[bad])}")
        r, J = np.concatenate(r), np.concatenate(J)
        hist.append(float(np.sqrt(np.mean(r ** 2))))
        step = -float(J @ r / (J @ J))
        logE += float(np.clip(step, -0.5, 0.5))
        if abs(step) < 1e-6:
            break
    return {"E": float(np.exp(logE)), "marker_rms_m": hist}


# ---------------------------------------------------------------- scale from forces


def contact_frames(frames: Frames, stride: int = 1) -> np.ndarray:
    return np.flatnonzero(frames.force > CONTACT_N)[::stride]


def fit_scale(est: ch.Estimator, mp: ch.ModelParams, targets, frames: Frames, idx, session: str = "val",
              red: ch.ReducedChain | None = None) -> float:
    """Stage 3: s* minimising the force error, from the estimate at scale 1 (force ∝ s).

    targets (n, m) shape targets of the frames idx (n,) of `frames` (session `session`, for
    messages; red: estimated on this reduced chain); frames whose estimate is not CONVERGED are
    left out. FitError, naming the frames,
    on non-finite targets or measured forces, or when no frame gives a force."""
    _require_finite("fit_scale", session, idx, targets, frames.force[idx])
    mp1 = mp._replace(log_scale=jnp.asarray(0.0))
    F_hat, _, status = ch.estimate_frames(est, mp1, targets, frames.pressure[idx],
                                          np.array(frames.pads)[frames.pad[idx]], progress=True, red=red)
    ok = status == inv.Status.CONVERGED
    F = frames.force[idx]
    s = float(np.sum(F_hat[ok] * F[ok]) / np.sum(F_hat[ok] ** 2)) if ok.any() else np.nan
    if not (np.isfinite(s) and s > 0):
        raise FitError(f"fit_scale: no positive scale from session {session!r}: {int(ok.sum())} of {len(idx)} "
                       f"frames estimated; failed frames {rg.listed(np.asarray(idx)[~ok])} "
                       f"(status {sorted(set(_status_names(status[~ok])))})")
    return s


def staged_calibration(est: ch.Estimator, data: RigData, key, stride: int = 8, red: ch.ReducedChain | None = None):
    """The staged calibration (module docstring, steps 1-3): (regressor params, ModelParams,
    info {"regressor_loss_final", "sweep_marker_rms_m" (when E is identified)}). A device whose
    file identifies neither E nor scale (the strip: no force data, gravity off) keeps its
    nominal E and scale 1. red: steps 2 and 3 on this reduced chain (trained at any material:
    it serves every E and scale)."""
    reg, hist = fit_regressor(data, key)
    info = {"regressor_loss_final": float(np.mean(hist[-50:]))}
    if not data.device.material.identify:
        return reg, ch.model_params(data.device.material.E, 1.0), info
    e_fit = fit_E_sweeps(est, data, data.device.material.E, red=red)
    val = data.frames["val"]
    idx = contact_frames(val, stride)
    targets = regressor_targets(reg, data, "val")[np.searchsorted(data.valid["val"], idx)]
    s = fit_scale(est, ch.model_params(e_fit["E"], 1.0), targets, val, idx, red=red)
    info["sweep_marker_rms_m"] = e_fit["marker_rms_m"]
    return reg, ch.model_params(e_fit["E"], s), info


# ---------------------------------------------------------------- the joint fit


@dataclass(frozen=True)
class JointOptions:
    steps: int = 20
    lr_model: float = 0.01      # adam step on log E, log s [-]
    lr_regressor: float = 1e-4
    n_chain: int = 3            # validation arm frames through the full chain (the same every step)
    n_sweep: int = 2            # finger sweep frames per step (forward model)
    n_regressor: int = 128      # training frames per step for the regressor's targets
    checkpoint_every: int = 5   # also the interval of the selection score
    n_select: int = 12          # selection-block frames scored at step 0 and every checkpoint
    fit_model: bool = True      # False for the strip (E and scale not identified)
    chain: str = "full"         # "reduced": the chain frames on the batched reduced chain
    n_chain_reduced: int = 120  # its frames, spread over the fit blocks' known-load frames (all: None)


def _optimizer(opts: JointOptions):
    return optax.multi_transform({"model": optax.adam(opts.lr_model), "regressor": optax.adam(opts.lr_regressor)},
                                 {"model": "model", "regressor": "regressor"})


def joint_loss_terms(theta, est: ch.Estimator, data: RigData, batch: dict, key, warm: dict,
                     red: ch.ReducedChain | None = None):
    """Loss terms of one minibatch and the chain frames left out of them.

    batch: {"regressor": (x, y) training samples, "sweep": sweep frame indices or None,
    "chain": validation frame indices through the chain}; key: dropout key (None: the
    deterministic evaluation loss); warm: per-frame previous EstimateResults (warm starts of
    the full chain, updated in place); red: run the chain frames on this batched reduced chain
    (`reduced_chain_terms`) instead of the full one frame by frame, and the sweep frames on its
    forward model.
    Returns (terms, failed): terms a dict of dimensionless scalars (the loss is their sum);
    failed {frame: status} of the chain frames whose estimate is not Status.CONVERGED
    (POOR_FIT included). Those are left out of the chain terms -- the mean is over the others,
    never with them: a failed estimate's force and markers are not an estimate (a NaN target
    gives the starting actuation, lam = [p, 0]). FitError naming the frames when every chain
    frame fails (no chain term is left to fit)."""
    reg = theta["regressor"]
    mp = theta["model"]
    x_tr, y_tr = batch["regressor"]
    # dropout in training (key given); key None: the deterministic evaluation loss
    terms = {"regressor": rg.mse_loss(reg, x_tr, y_tr, key, key is not None)}
    if batch["sweep"] is not None and len(batch["sweep"]):
        f = data.frames["sweep"]
        errs = []
        for k in batch["sweep"]:
            m, _ = ch.forward_markers(est, mp, f.pressure[k], None, red)
            errs.append(jnp.mean(((m - f.markers[k]) / MARKER_SCALE) ** 2))
        terms["sweep_markers"] = jnp.mean(jnp.stack(errs))
    session = "val"
    f = data.frames[session]
    if red is not None:
        rows = np.searchsorted(data.valid[session], batch["chain"])
        targets = rg.apply(reg, jnp.asarray(data.X[session][rows]))
        chain_terms, failed = reduced_chain_terms(est, red, mp, targets, np.asarray(batch["chain"]), data)
        return terms | chain_terms, failed
    m_err, f_err, failed = [], [], {}
    for k in batch["chain"]:
        row = int(np.searchsorted(data.valid[session], k))
        target = rg.apply(reg, jnp.asarray(data.X[session][row: row + 1]))[0]
        pad = float(np.array(f.pads)[f.pad[k]]) if est.moving_contact else None
        force, markers, res = ch.chain_frame(est, mp, target, f.pressure[k], pad, previous=warm.get(k))
        # the status is concrete here: the estimate runs on stop_gradient inputs
        if int(res.status) != inv.Status.CONVERGED:
            failed[int(k)] = int(res.status)
            warm.pop(k, None)  # a failed estimate is no warm start
            continue
        warm[k] = res
        # relative to each marker's distance from the base, in %: the scoring metric's weighting
        dist = np.linalg.norm(f.markers[k] - base_point(data.device), axis=-1)
        m_err.append(jnp.mean(jnp.sum((markers - f.markers[k]) ** 2, -1) / (0.01 * dist) ** 2))
        if est.moving_contact:
            f_err.append(((force - f.force[k]) / FORCE_SCALE) ** 2)
    if len(batch["chain"]) and len(failed) == len(batch["chain"]):
        raise FitError(f"joint loss: no chain frame estimated: session {session!r}, frames {list(failed)} "
                       f"(status {_status_names(failed.values())})")
    if m_err:
        terms["chain_markers"] = jnp.mean(jnp.stack(m_err))
    if f_err:
        terms["chain_force"] = jnp.mean(jnp.stack(f_err))
    return terms, failed


@partial(jax.jit, static_argnames=("spec",))
def _reduced_chain_vjp(rm, spec, params, targets, known, cam, dist, F, weight, cotangent):
    """One contact point's frames through the batched reduced chain: (marker sum, force sum,
    status (n,), d(cotangent . sums)/d params, .../d targets) -- sums over the frames with
    weight 1 whose estimate converged of each frame's mean squared marker error relative to
    1 % of its distance to the base, and of ((F_hat - F) / FORCE_SCALE)^2."""
    from fem_jax import batch as bt

    def sums(p, t):
        lam, markers, res = bt.differentiable_estimate_batch(rm, spec, p, t, known)
        ok = (res.status == inv.Status.CONVERGED) & (weight > 0)
        m = jnp.mean(jnp.sum((markers[:, :, (0, 2)] - cam) ** 2, -1) / (0.01 * dist) ** 2, axis=1)
        f = ((lam[:, -1] - F) / FORCE_SCALE) ** 2
        return jnp.stack([jnp.sum(jnp.where(ok, m, 0.0)), jnp.sum(jnp.where(ok, f, 0.0))]), res.status

    out, vjp, status = jax.vjp(sums, params, targets, has_aux=True)
    g_params, g_targets = vjp(cotangent)
    return out[0], out[1], status, g_params, g_targets


def _linear_surrogate(value, grads, primals):
    """A scalar equal to value whose gradient with respect to primals is grads (a pytree like
    primals): value + grads . (primals - stop_gradient(primals)). It splices a gradient computed
    in a jitted call into the eager loss that the optimizer differentiates."""
    sg = jax.lax.stop_gradient
    dots = jax.tree_util.tree_map(lambda g, x: jnp.sum(sg(g) * (x - sg(x))), grads, primals)
    return sg(value) + sum(jax.tree_util.tree_leaves(dots))


def reduced_chain_terms(est: ch.Estimator, red: ch.ReducedChain, mp: ch.ModelParams, targets, frames, data: RigData):
    """The joint loss's chain terms over validation frames `frames` (n,) on the batched reduced
    chain: (terms {"chain_markers", "chain_force" (finger)}, failed {frame: status}) as
    `joint_loss_terms` defines them (means over the converged frames), differentiable in mp and
    targets (n, m) (the regressor's outputs). Each contact point's frames are padded to the
    largest group's count, so the jitted chain compiles once per rig."""
    if not len(frames):
        return {}, {}
    f = data.frames["val"]
    params = ch.fem_params(est, mp)
    pad_x = np.array(f.pads)[f.pad[frames]] if f.pads else np.zeros(len(frames))
    try:
        groups = ch.contact_groups(est, red, pad_x, len(frames))
    except ValueError as err:
        raise FitError(f"joint loss, validation frames: {err}") from None
    size = max(len(g) for _, g in groups)
    n_ok = 0
    parts, failed = [], {}
    for x, g in groups:
        rm, spec = red.problems[x]
        rows = np.concatenate([g, np.repeat(g[:1], size - len(g))])  # padding: weight 0
        weight = jnp.asarray(np.arange(size) < len(g), float)
        k = frames[rows]
        known = ch.measured_pressure(est, f.pressure[k])[:, None] if est.device.has_pressure else np.zeros((size, 0))
        dist = np.linalg.norm(f.markers[k] - base_point(data.device), axis=-1)
        parts.append((rows, k, weight, known, dist, rm, spec))
    # the mean over converged frames needs their count first: statuses come from a forward pass
    # inside the same jitted call, so the count is applied as the cotangent's scale after it
    outs = []
    for rows, k, weight, known, dist, rm, spec in parts:
        t = targets[rows]
        out = _reduced_chain_vjp(rm, spec, jax.lax.stop_gradient(params), jax.lax.stop_gradient(t), jnp.asarray(known),
                                 jnp.asarray(f.markers[k]), jnp.asarray(dist), jnp.asarray(np.nan_to_num(f.force[k])),
                                 weight, jnp.asarray([1.0, 1.0 if est.moving_contact else 0.0]))
        status = np.asarray(out[2])
        ok = (status == inv.Status.CONVERGED) & (np.asarray(weight) > 0)
        n_ok += int(ok.sum())
        for j in np.flatnonzero(~ok & (np.asarray(weight) > 0)):
            failed[int(k[j])] = int(status[j])
        outs.append((out, t))
    if not n_ok:
        raise FitError(f"joint loss: no chain frame estimated on the reduced chain: session 'val', frames "
                       f"{rg.listed(np.asarray(list(failed)))} (status {_status_names(failed.values())})")
    m_terms, f_terms = [], []
    for (m_sum, f_sum, _, g_p, g_t), t in outs:
        # the marker and force sums share the cotangent (1, 1): the surrogate carries their
        # summed gradient on the marker term, the force term carries only its value
        g_p = jax.tree_util.tree_map(lambda a: a / n_ok, g_p)
        g_t = g_t / n_ok
        m_terms.append(_linear_surrogate(m_sum / n_ok, (g_p, g_t), (params, t)))
        f_terms.append(f_sum / n_ok)
    terms = {"chain_markers": sum(m_terms)}
    if est.moving_contact:
        terms["chain_force"] = jax.lax.stop_gradient(sum(f_terms))
    return terms, failed


SELECT_BLOCK_S = 2.0  # [s] the validation session alternates fit / selection blocks of this length


def known_load_frames(frames: Frames) -> np.ndarray:
    """Frames whose load point is known: in contact (measured force) with the arm at a
    recorded contact point. Only these go through the full chain in the joint loss -- a hand
    push (unknown point, no force; all the strip's recordings) informs only the regressor."""
    return np.flatnonzero((frames.force > CONTACT_N) & (frames.pad >= 0))


def validation_split(data: RigData) -> tuple[np.ndarray, np.ndarray]:
    """(fit, select) frame indices of the validation session in alternating 2 s blocks --
    blocks, not alternating frames, because neighbouring frames are nearly the same shape.
    Candidates: the finger's frames in contact, the strip's frames with a regressor input."""
    f = data.frames["val"]
    pool = contact_frames(f) if data.device.contact == "one" else data.valid["val"]
    odd = (np.floor((f.t[pool] - f.t[0]) / SELECT_BLOCK_S).astype(int) % 2) == 1
    return pool[~odd], pool[odd]


def _evenly(idx: np.ndarray, n: int) -> np.ndarray:
    """At most n of the indices idx, spread evenly over them (deterministic)."""
    return idx[np.linspace(0, len(idx) - 1, min(n, len(idx))).astype(int)] if len(idx) else idx


def selection_frames(data: RigData, n: int) -> np.ndarray:
    """n selection-block frames spread evenly over the block (the same every call)."""
    return _evenly(validation_split(data)[1], n)


def frame_errors(device: dv.Device, markers, cam_markers, F_hat, F, status):
    """Per-frame errors of estimates: the one scoring policy of the selection score and the
    experiment's test scores.

    markers, cam_markers: (n, k, 2) estimated and camera markers [m]; F_hat, F: (n,) estimated
    and measured contact force [N] (contact "one" a frame; else ignored); status: (n,) estimate status.
    Returns (marker_pct (n, k): |estimated - camera| / that marker's distance to the base [%];
    force_pct (n,): |F_hat - F| / FORCE_RANGE [%], NaN without a single contact force).
    A frame whose status is not Status.CONVERGED (failed, or POOR_FIT: no shape the actuators
    can make fits its target) counts as FAILED_PCT in both, rather than being dropped: dropping
    it would score a fit that fails the hard frames better than one that estimates them."""
    ok = np.asarray(status) == inv.Status.CONVERGED
    dist = np.linalg.norm(cam_markers - base_point(device), axis=-1)
    marker_pct = np.where(ok[:, None], 100 * np.linalg.norm(markers - cam_markers, axis=-1) / dist, FAILED_PCT)
    force_pct = np.full(len(ok), np.nan)
    if device.contact == "one":
        force_pct = np.where(ok, 100 * np.abs(np.asarray(F_hat) - F) / FORCE_RANGE, FAILED_PCT)
    return marker_pct, force_pct


def selection_score(theta, est: ch.Estimator, data: RigData, idx, red: ch.ReducedChain | None = None) -> float:
    """The scoring metric on validation frames idx that the joint loss never sees: mean
    relative marker error [% of each marker's distance to the base], plus for the finger the
    mean absolute force error [% of 5 N]; failed frames count as 100 % (`frame_errors`). red:
    estimated on this reduced chain."""
    f = data.frames["val"]
    rows = np.searchsorted(data.valid["val"], idx)
    targets = regressor_targets(theta["regressor"], data, "val")[rows]
    pad_x = np.array(f.pads)[f.pad[idx]] if f.pads else np.zeros(len(idx))
    F_hat, markers, status = ch.estimate_frames(est, theta["model"], targets, f.pressure[idx], pad_x, red=red)
    marker_pct, force_pct = frame_errors(data.device, markers, f.markers[idx], F_hat, f.force[idx], status)
    per_frame = marker_pct.mean(axis=1) + (force_pct if data.device.contact == "one" else 0.0)
    return float(per_frame.mean())


def chain_frames(data: RigData, n: int | None) -> np.ndarray:
    """The joint loss's full-chain frames (n None: all of them, for the reduced chain): n frames spread evenly over the validation fit
    blocks' frames with a known load point -- the same every step, because a frame
    warm-started from its own last estimate costs ~0.6 s with its gradient and a cold one
    3-5 s (finger), and because a fixed set gives a deterministic chain term (3 random frames a
    step made the step losses vary 5x and adam random-walk E and s)."""
    frames = np.intersect1d(validation_split(data)[0], known_load_frames(data.frames["val"]))
    return frames if n is None else _evenly(frames, n)


def _batch(data: RigData, opts: JointOptions, key, step: int, train_xy, chain) -> dict:
    rng = np.random.default_rng(np.asarray(jax.random.key_data(jax.random.fold_in(key, step))).astype(np.uint32))
    x, y = train_xy
    i = rng.choice(len(x), min(opts.n_regressor, len(x)), replace=False)
    sweep = (rng.choice(sweep_frames(data, 24), opts.n_sweep, replace=False)
             if "sweep" in data.frames and opts.n_sweep else None)
    return {"regressor": (jnp.asarray(x[i]), jnp.asarray(y[i])), "sweep": sweep, "chain": chain}


# ---------------------------------------------------------------- checkpoints

CHECKPOINT_FORMAT = "calibration.identify.joint_fit/2"
_META, _SHA = "__meta__", "__sha256__"  # the npz entries of the JSON metadata and the checksum
START_TOL = 1e-6  # a resumed fit's start may differ by this much (relative) from the checkpoint's


class CheckpointError(ValueError):
    """A checkpoint that is not resumed: unreadable, truncated, corrupt, not data-only, or of
    another fit. The message names the file."""


def _sha256(head: str, named_arrays) -> str:
    """sha256 over head and, for each (name, array), its name, dtype, shape and bytes."""
    h = hashlib.sha256(head.encode())
    for name, a in named_arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _checksum(meta_json: str, arrays: dict) -> str:
    """sha256 over the metadata and every array's name, dtype, shape and bytes."""
    return _sha256(meta_json, ((name, arrays[name]) for name in sorted(arrays)))


def write_checkpoint(path, meta: dict, arrays: dict) -> None:
    """Write a checkpoint atomically: one .npz of plain numeric arrays (nothing pickled) with
    the JSON-able `meta` and a sha256 over both (`read_checkpoint` checks it)."""
    meta_json = json.dumps({"format": CHECKPOINT_FORMAT, **meta})
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    buf = io.BytesIO()
    np.savez(buf, **arrays, **{_META: np.array(meta_json), _SHA: np.array(_checksum(meta_json, arrays))})
    atomic_write(Path(path), buf.getvalue())


def read_checkpoint(path) -> tuple[dict, dict]:
    """(meta, arrays) of a checkpoint written by `write_checkpoint`, verified. Never unpickles
    (allow_pickle=False: a crafted file cannot run code); CheckpointError naming the file when
    it is unreadable or truncated, not this format, or fails its checksum (a flipped bit)."""
    path = Path(path)

    def refuse(why):
        return CheckpointError(f"{path}: {why}; remove it to start afresh")

    try:
        with np.load(path, allow_pickle=False) as z:
            contents = {k: z[k] for k in z.files}
    except Exception as e:  # zip, CRC, header, pickle, EOF ... errors: whatever it is, the file is unusable
        raise refuse(f"unreadable checkpoint ({type(e).__name__}: {e})") from e
    meta_json, sha = contents.pop(_META, None), contents.pop(_SHA, None)
    if meta_json is None or sha is None:
        raise refuse("not a joint-fit checkpoint (no metadata or checksum)")
    meta_json = str(meta_json)
    if _checksum(meta_json, contents) != str(sha):
        raise refuse("checksum mismatch: the file is corrupt or was edited")
    meta = json.loads(meta_json)
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise refuse(f"format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    return meta, contents


def save_calibration(path, device: dv.Device, regressor, mp: ch.ModelParams) -> Path:
    """Write a calibration (the regressor's parameters and E, scale) for deployment, atomically,
    in the checkpoint format (plain arrays and a sha256, nothing pickled). Returns the path."""
    leaves = jax.tree_util.tree_leaves(regressor)
    n_seg = int(regressor.norm.x_mean.shape[0])
    n_out = int(regressor.norm.y_mean.shape[0])
    members = regressor.size if isinstance(regressor, rg.Ensemble) else 1
    meta = {"kind": "calibration", "device": device.id, "regressor": device.readout["regressor"],
            "n_seg": n_seg, "n_out": n_out, "members": members, "E_pa": float(np.exp(mp.log_E)), "scale": float(np.exp(mp.log_scale))}
    arrays = {f"regressor/{i:03d}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays |= {"model/log_E": np.asarray(mp.log_E), "model/log_scale": np.asarray(mp.log_scale)}
    write_checkpoint(path, meta, arrays)
    return Path(path)


def load_calibration(path, device: dv.Device):
    """(regressor params, ModelParams, meta) of a calibration `save_calibration` wrote, for
    `device`; CheckpointError naming the file when it is unreadable, corrupt, not a calibration,
    of another device or regressor kind, or its arrays do not fit that regressor."""
    meta, arrays = read_checkpoint(path)
    refuse = lambda why: CheckpointError(f"{path}: {why}")
    if meta.get("kind") != "calibration":
        raise refuse("not a calibration (a joint-fit checkpoint? the main job writes calibration_<device>.npz)")
    if meta["device"] != device.id or meta["regressor"] != device.readout["regressor"]:
        raise refuse(f"a calibration of device {meta['device']!r} ({meta['regressor']}), not of {device.id!r} "
                     f"({device.readout['regressor']})")
    # "members" absent: a file from before the ensembles, one network
    template = init_regressor(device, jax.random.PRNGKey(0), meta["n_seg"], meta["n_out"],
                              members=int(meta.get("members", 1)))
    leaves, treedef = jax.tree_util.tree_flatten(template)
    got = [arrays.get(f"regressor/{i:03d}") for i in range(len(leaves))]
    if len(arrays) != len(leaves) + 2 or any(g is None or g.shape != np.shape(t) for g, t in zip(got, leaves)):
        raise refuse(f"its arrays do not fit a {meta['regressor']} regressor of {meta['n_seg']} inputs and "
                     f"{meta['n_out']} outputs ({meta.get('members', 1)} member(s))")
    reg = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(g) for g in got])
    mp = ch.ModelParams(jnp.asarray(arrays["model/log_E"]), jnp.asarray(arrays["model/log_scale"]))
    return reg, mp, meta


def data_digest(data: RigData) -> str:
    """sha256 of everything a fit reads of the data: the rig and, per session, its frames,
    shape vectors, regressor inputs and valid frames -- bit for bit (loading a recording runs
    no iterative solve: the same files give the same bytes in every process)."""
    return _sha256(data.rig, ((f"{s}/{name}", a) for s in sorted(data.frames)
                              for name, a in [*zip(data.frames[s]._fields, data.frames[s]), ("Y", data.Y[s]),
                                              ("X", data.X[s]), ("valid", data.valid[s])]))


def _split_start(theta0) -> dict:
    """The start as two flat float64 vectors: "model" (log E, log s: differences are relative
    changes of E and s) and "rest" (the regressor and any other entry)."""
    flat = lambda t: np.asarray(jax.flatten_util.ravel_pytree(t)[0], np.float64).ravel()
    return {"model": flat(theta0["model"]), "rest": flat({k: v for k, v in theta0.items() if k != "model"})}


def _start_deviation(saved: dict, theta0) -> float:
    """Largest relative difference between a checkpoint's start and theta0: |d log E|, |d log s|,
    and the other entries' |difference| / their largest magnitude (inf: other sizes)."""
    now, dev = _split_start(theta0), 0.0
    for part, b in now.items():
        a = saved.get(f"start/{part}")
        if a is None or a.shape != b.shape:
            return np.inf
        scale = 1.0 if part == "model" else max(float(np.max(np.abs(b), initial=0.0)), 1e-300)
        dev = max(dev, float(np.max(np.abs(a - b), initial=0.0)) / scale)
    return dev


def _all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


def _tree_arrays(prefix: str, tree) -> dict:
    return {f"{prefix}/{i}": np.asarray(leaf) for i, leaf in enumerate(jax.tree_util.tree_leaves(tree))}


def _tree_from(arrays: dict, prefix: str, template, path: Path):
    """The pytree `template`'s structure filled with arrays[prefix/i]; CheckpointError if a leaf
    is missing or its shape or dtype is not the template's (another model or regressor)."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    out = []
    for i, t in enumerate(leaves):
        a = arrays.get(f"{prefix}/{i}")
        t = np.asarray(t)
        if a is None or a.shape != t.shape or a.dtype != t.dtype:
            got = "missing" if a is None else f"{a.dtype}{a.shape}"
            raise CheckpointError(f"{path}: {prefix} entry {i} is {got}, this fit's is {t.dtype}{t.shape}; "
                                  "remove it to start afresh")
        out.append(jnp.asarray(a))
    return jax.tree_util.tree_unflatten(treedef, out)


def _fit_identity(data: RigData, opts: JointOptions, key) -> dict:
    """What must match exactly for a checkpoint to be resumed: the data, the options and the
    PRNG key (the start is compared with a tolerance: `_start_deviation`)."""
    return {"data": data_digest(data), "options": dataclasses.asdict(opts),
            "key": np.asarray(jax.random.key_data(key)).ravel().tolist()}


def check_checkpoint(path, data: RigData, opts: JointOptions, key) -> tuple[dict, dict]:
    """(meta, arrays) of the checkpoint at path if it is intact (`read_checkpoint`) and of a
    joint fit of these data, options and PRNG key -- checkable before the staged fit that gives
    the start (`joint_fit` checks the start when it resumes); else CheckpointError naming the file."""
    meta, arrays = read_checkpoint(path)
    saved, identity = meta.get("fit", {}), _fit_identity(data, opts, key)
    for field in ("data", "options", "key"):
        if saved.get(field) != identity[field]:
            raise CheckpointError(f"{path}: checkpoint of a different fit (its {field} differ); "
                                  "remove it to start afresh")
    return meta, arrays


def _resume(path: Path, data: RigData, opts: JointOptions, key, theta0, state0):
    """(step, theta, state, history, best) from the checkpoint at path, refused with a
    CheckpointError naming the file when it is corrupt or belongs to another fit."""
    meta, arrays = check_checkpoint(path, data, opts, key)
    dev = _start_deviation(arrays, theta0)
    if not dev <= START_TOL:
        raise CheckpointError(f"{path}: checkpoint of a different fit (its start differs by {dev:.3g}, "
                              f"relative; tolerance {START_TOL:g}); remove it to start afresh")
    theta = _tree_from(arrays, "theta", theta0, path)
    if not _all_finite(theta):
        raise CheckpointError(f"{path}: non-finite values in theta; remove it to start afresh")
    b = meta["best"]
    best = None if b is None else (b["score"], b["step"], _tree_from(arrays, "best", theta0, path))
    return meta["step"], theta, _tree_from(arrays, "state", state0, path), meta["history"], best


def _save(path: Path, identity: dict, theta0, step: int, theta, state, history: dict, best) -> None:
    arrays = {f"start/{k}": v for k, v in _split_start(theta0).items()}
    arrays |= _tree_arrays("theta", theta) | _tree_arrays("state", state)
    if best is not None:
        arrays |= _tree_arrays("best", best[2])
    write_checkpoint(path, {"fit": identity, "step": step, "history": history,
                            "best": None if best is None else {"score": best[0], "step": best[1]}}, arrays)


# ---------------------------------------------------------------- the joint loop


def joint_fit(theta0: dict, est: ch.Estimator, data: RigData, opts: JointOptions, key,
              checkpoint: Path | None = None, progress: bool = True, stop_after: int | None = None,
              red: ch.ReducedChain | None = None):
    """The joint loop (see module docstring); returns (theta, history): history["steps"] the
    loss terms of every step (and "chain_failed": how many of its chain frames were left out,
    status not CONVERGED), history["selection"] the selection scores [%] by step and
    history["chosen_step"] the step whose theta is returned.

    The chain frames come from the validation session's fit blocks; at step 0 (the start,
    e.g. the staged solution) and at every checkpoint the selection score (`selection_score`,
    on the selection blocks the loss never sees) is evaluated, and the returned theta is the
    best scored one -- so the joint fit cannot return something worse on held-out validation
    data than what it started from. With no selection frames the last theta is returned.
    red: the chain, sweep and selection frames on this reduced chain (opts.chain "reduced").

    checkpoint: file holding the loop's state (`write_checkpoint`), rewritten atomically every
    opts.checkpoint_every steps. An existing one is checked before any work and resumed, in
    this process or another, if it belongs to the same fit: the same data, options and key,
    and a start within START_TOL (the staged E comes from sparse solves that differ between
    processes in the ~10th digit); otherwise CheckpointError naming the file. stop_after: stop
    (as if killed) after this many steps of this call -- for testing the resume.
    FitError, naming the frames, on non-finite inputs or losses (before the theta update)."""
    from tqdm import tqdm

    opt = _optimizer(opts)
    identity = _fit_identity(data, opts, key)
    theta, state, start = theta0, opt.init(theta0), 0
    history = {"steps": [], "selection": [], "chosen_step": None}
    best = None  # (score, step, theta)
    if checkpoint is not None and Path(checkpoint).exists():
        start, theta, state, history, best = _resume(Path(checkpoint), data, opts, key, theta0, state)
    select_idx = selection_frames(data, opts.n_select)
    warm: dict = {}
    if (opts.chain == "reduced") != (red is not None):
        raise ValueError(f"joint fit: options ask for the {opts.chain!r} chain, "
                         f"{'no' if red is None else 'a'} reduced chain given")
    chain = chain_frames(data, opts.n_chain_reduced if red is not None else opts.n_chain)
    train_xy = training_set(data)  # FitError on non-finite training frames
    val = data.frames["val"]
    _require_finite("joint fit (chain frames)", "val", chain, val.markers[chain], val.force[chain])
    if "sweep" in data.frames and opts.n_sweep:
        sw = data.frames["sweep"]
        _require_finite("joint fit", "sweep", np.arange(len(sw.pressure)), sw.pressure)
        cand = sweep_frames(data, 24)
        _require_finite("joint fit", "sweep", cand, sw.markers[cand])

    def total(th, batch, k):
        if not opts.fit_model:
            th = {**th, "model": jax.lax.stop_gradient(th["model"])}
        terms, failed = joint_loss_terms(th, est, data, batch, k, warm, red)
        return sum(terms.values()), (terms, failed)

    def consider(step, th):
        nonlocal best
        if len(select_idx):
            score = selection_score(th, est, data, select_idx, red)
            history["selection"].append({"step": step, "score": score})
            if best is None or score < best[0]:
                best = (score, step, jax.device_get(th))

    if start == 0:
        consider(0, theta)
    done = 0
    bar = tqdm(range(start, opts.steps), desc=f"joint {data.rig}", unit="step", disable=not progress)
    for step in bar:
        batch = _batch(data, opts, key, step, train_xy, chain)
        (loss, (terms, failed)), g = jax.value_and_grad(total, has_aux=True)(
            theta, batch, jax.random.fold_in(key, 10_000 + step))
        if not (np.isfinite(float(loss)) and _all_finite(g)):
            bad = [k for k, v in terms.items() if not np.isfinite(float(v))]
            raise FitError(f"joint fit step {step}: non-finite loss or gradient (terms {bad or 'finite'}; "
                           f"sweep frames {[] if batch['sweep'] is None else batch['sweep'].tolist()}, "
                           f"val chain frames {np.asarray(chain).tolist()})")
        if failed and progress:
            tqdm.write(f"joint {data.rig} step {step}: {len(failed)} of {len(chain)} chain frames left out, "
                       f"val frames {list(failed)} (status {_status_names(failed.values())})")
        updates, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
        history["steps"].append({k: float(v) for k, v in terms.items()}
                                | {"total": float(loss), "chain_failed": len(failed)})
        done += 1
        last = step + 1 == opts.steps
        killed = stop_after is not None and done >= stop_after
        if (step + 1) % opts.checkpoint_every == 0 or last:
            consider(step + 1, theta)
        bar.set_postfix(loss=f"{float(loss):.3g}", best=f"{best[0]:.3g}@{best[1]}" if best else "-")
        if checkpoint is not None and ((step + 1) % opts.checkpoint_every == 0 or last or killed):
            _save(Path(checkpoint), identity, theta0, step + 1, theta, state, history, best)
        if killed:
            break
    if best is not None and start + done >= opts.steps:
        history["chosen_step"] = best[1]
        return best[2], history
    history["chosen_step"] = start + done
    return theta, history


def strip_invariance_markers(est: ch.Estimator, forces, E: float, factor: float):
    """Markers (n_markers, 2) of the strip's estimator model under pad forces at modulus E and
    under (factor E, factor forces): identical, since with gravity off the equilibrium
    s f_int(u; E) = f depends on (E, f) only through f / E (so E and the force scale trade off
    exactly and the strip's E is not identifiable from shapes alone)."""
    out = []
    for e, f in ((E, forces), (factor * E, factor * np.asarray(forces))):
        p = ch.fem_params(est, ch.model_params(e))._replace(forces=jnp.asarray(f, float))
        res = equilibrium(est.model, p)
        out.append(np.asarray(effector_positions(est.model, full_displacement(est.model, res.u), "markers")[:, (0, 2)]))
    return out
