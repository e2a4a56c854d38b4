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

Fits checkpoint every few steps (atomic) and resume from the checkpoint to the same result.
"""
from __future__ import annotations

import json
import os
import pickle
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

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


@dataclass
class RigData:
    """A dataset prepared for identification (never its truth file): frames per session,
    nominal shape vectors Y (n, m), regressor inputs X, and `valid` the frames that have a
    regressor input (the strip's first WINDOW - 1 frames have no full window)."""

    rig: str
    frames: dict
    Y: dict
    X: dict
    valid: dict


def prepare(path) -> RigData:
    d = load_dataset(path)
    frames, Y, X, valid = {}, {}, {}, {}
    for s, rec in d.recordings.items():
        f = aligned_frames(rec, d.camera)
        frames[s] = f
        Y[s] = nominal_shape_vector(d.rig, f.markers)
        if d.rig == "strip":
            X[s] = rg.windows(f.resistance, WINDOW)
            valid[s] = np.arange(WINDOW - 1, len(f.t))
        else:
            X[s] = f.resistance
            valid[s] = np.arange(len(f.t))
    return RigData(d.rig, frames, Y, X, valid)


def regressor_targets(params, data: RigData, session: str) -> np.ndarray:
    """Regressor outputs (n_valid, m) for a session's valid frames."""
    return np.asarray(rg.apply(params, jnp.asarray(data.X[session])))


def training_set(data: RigData):
    sessions = ["train"] + (["sweep"] if "sweep" in data.frames else [])
    x = np.concatenate([data.X[s] for s in sessions])
    y = np.concatenate([data.Y[s][data.valid[s]] for s in sessions])
    return x, y


def fit_regressor(data: RigData, key, steps: int = 3000, lr: float = 2e-3, batch: int = 64):
    """Stage 1: the regressor on nominal shape vectors of the training frames."""
    x, y = training_set(data)
    k_init, k_fit = jax.random.split(key)
    init = rg.init_strip_cnn if data.rig == "strip" else rg.init_finger_mlp
    params = init(k_init, n_seg=x.shape[-1], n_out=y.shape[1], norm=rg.fit_normalisation(x, y))
    return rg.fit(params, x, y, steps, lr, min(batch, len(x)), k_fit)


# ---------------------------------------------------------------- E from the pressure sweeps


def _forward_markers(est: ch.Estimator, mp: ch.ModelParams, pressure, u0):
    p = ch.fem_params(est, mp)._replace(pressure=jnp.asarray(pressure, float))
    res = equilibrium(est.model, p, u0=u0)
    return effector_positions(est.model, full_displacement(est.model, res.u), "markers")[:, (0, 2)], res


def sweep_frames(data: RigData, n: int = 12) -> np.ndarray:
    """Indices of n sweep frames spread over the upper 70 % of the pressure range (informative)."""
    p = data.frames["sweep"].pressure
    idx = np.flatnonzero(p > 0.3 * p.max())
    return idx[np.linspace(0, len(idx) - 1, n).astype(int)]


def fit_E_sweeps(est: ch.Estimator, data: RigData, E0: float, iters: int = 6, n_frames: int = 12) -> dict:
    """Stage 2 (finger): Gauss-Newton on log E of the forward markers at the measured sweep
    pressures against the camera markers. Returns E [Pa], the marker RMS [m] per iteration."""
    f = data.frames["sweep"]
    idx = sweep_frames(data, n_frames)
    logE = float(np.log(E0))
    u = [None] * len(idx)
    hist = []
    for _ in range(iters):
        r, J = [], []
        for j, k in enumerate(idx):
            def fwd(le):
                m, res = _forward_markers(est, ch.ModelParams(le, jnp.asarray(0.0)), f.pressure[k], u[j])
                return m, res.u
            (m, u_new), (dm, _) = jax.jvp(fwd, (jnp.asarray(logE),), (jnp.asarray(1.0),))
            u[j] = u_new
            r.append(np.asarray(m - f.markers[k]).ravel())
            J.append(np.asarray(dm).ravel())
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


def fit_scale(est: ch.Estimator, mp: ch.ModelParams, targets, frames: Frames, idx) -> float:
    """Stage 3: s* minimising the force error, from the estimate at scale 1 (force ∝ s)."""
    mp1 = mp._replace(log_scale=jnp.asarray(0.0))
    F_hat, _, status = ch.estimate_frames(est, mp1, targets, frames.pressure[idx],
                                          np.array(frames.pads)[frames.pad[idx]], progress=True)
    ok = status == 0
    F = frames.force[idx]
    return float(np.sum(F_hat[ok] * F[ok]) / np.sum(F_hat[ok] ** 2))


# ---------------------------------------------------------------- the joint fit


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path, obj) -> None:
    """Results as JSON, written atomically (a reader never sees half a file)."""
    _atomic_write_bytes(Path(path), (json.dumps(obj, indent=1) + "\n").encode())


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


def _optimizer(opts: JointOptions):
    return optax.multi_transform({"model": optax.adam(opts.lr_model), "regressor": optax.adam(opts.lr_regressor)},
                                 {"model": "model", "regressor": "regressor"})


def joint_loss_terms(theta, est: ch.Estimator, data: RigData, batch: dict, key, warm: dict):
    """Loss terms (dict of scalars, dimensionless) of one minibatch; warm: per-frame previous
    EstimateResults (warm starts, updated in place)."""
    reg = theta["regressor"]
    mp = theta["model"]
    x_tr, y_tr = batch["regressor"]
    # dropout in training (key given); key None: the deterministic evaluation loss
    terms = {"regressor": rg.mse_loss(reg, x_tr, y_tr, key, key is not None)}
    if batch["sweep"] is not None:
        f = data.frames["sweep"]
        errs = []
        for k in batch["sweep"]:
            m, _ = _forward_markers(est, mp, f.pressure[k], None)
            errs.append(jnp.mean(((m - f.markers[k]) / MARKER_SCALE) ** 2))
        terms["sweep_markers"] = jnp.mean(jnp.stack(errs))
    session = "val"
    f = data.frames[session]
    m_err, f_err = [], []
    for k in batch["chain"]:
        row = int(np.searchsorted(data.valid[session], k))
        target = rg.apply(reg, jnp.asarray(data.X[session][row: row + 1]))[0]
        pad = None if data.rig == "strip" else float(np.array(f.pads)[f.pad[k]])
        force, markers, res = ch.chain_frame(est, mp, target, f.pressure[k], pad, previous=warm.get(k))
        warm[k] = res
        # relative to each marker's distance from the base, in %: the scoring metric's weighting
        dist = np.linalg.norm(f.markers[k] - base_point(data.rig), axis=-1)
        m_err.append(jnp.mean(jnp.sum((markers - f.markers[k]) ** 2, -1) / (0.01 * dist) ** 2))
        if data.rig == "finger":
            f_err.append(((force - f.force[k]) / FORCE_SCALE) ** 2)
    if m_err:
        terms["chain_markers"] = jnp.mean(jnp.stack(m_err))
    if f_err:
        terms["chain_force"] = jnp.mean(jnp.stack(f_err))
    return terms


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
    pool = contact_frames(f) if data.rig == "finger" else data.valid["val"]
    odd = (np.floor((f.t[pool] - f.t[0]) / SELECT_BLOCK_S).astype(int) % 2) == 1
    return pool[~odd], pool[odd]


def _evenly(idx: np.ndarray, n: int) -> np.ndarray:
    """At most n of the indices idx, spread evenly over them (deterministic)."""
    return idx[np.linspace(0, len(idx) - 1, min(n, len(idx))).astype(int)] if len(idx) else idx


def selection_frames(data: RigData, n: int) -> np.ndarray:
    """n selection-block frames spread evenly over the block (the same every call)."""
    return _evenly(validation_split(data)[1], n)


def selection_score(theta, est: ch.Estimator, data: RigData, idx) -> float:
    """The scoring metric on validation frames idx that the joint loss never sees: mean
    relative marker error [% of each marker's distance to the base], plus for the finger the
    mean absolute force error [% of 5 N]; frames that do not converge count as 100 %."""
    f = data.frames["val"]
    rows = np.searchsorted(data.valid["val"], idx)
    targets = regressor_targets(theta["regressor"], data, "val")[rows]
    pad_x = np.array(f.pads)[f.pad[idx]] if f.pads else np.zeros(len(idx))
    F_hat, markers, status = ch.estimate_frames(est, theta["model"], targets, f.pressure[idx], pad_x)
    ok = status == 0
    dist = np.linalg.norm(f.markers[idx] - base_point(data.rig), axis=-1)
    rel = np.linalg.norm(markers - f.markers[idx], axis=-1) / dist
    per_frame = np.where(ok, 100 * rel.mean(axis=1), 100.0)
    if data.rig == "finger":
        per_frame = per_frame + np.where(ok, 100 * np.abs(F_hat - f.force[idx]) / FORCE_RANGE, 100.0)
    return float(per_frame.mean())


def chain_frames(data: RigData, n: int) -> np.ndarray:
    """The joint loss's full-chain frames: n frames spread evenly over the validation fit
    blocks' frames with a known load point -- the same every step, because a frame
    warm-started from its own last estimate costs ~0.6 s with its gradient and a cold one
    3-5 s (finger), and because a fixed set gives a deterministic chain term (3 random frames a
    step made the step losses vary 5x and adam random-walk E and s)."""
    return _evenly(np.intersect1d(validation_split(data)[0], known_load_frames(data.frames["val"])), n)


def _batch(data: RigData, opts: JointOptions, key, step: int, train_xy, chain) -> dict:
    rng = np.random.default_rng(np.asarray(jax.random.key_data(jax.random.fold_in(key, step))).astype(np.uint32))
    x, y = train_xy
    i = rng.choice(len(x), min(opts.n_regressor, len(x)), replace=False)
    sweep = rng.choice(sweep_frames(data, 24), opts.n_sweep, replace=False) if "sweep" in data.frames else None
    return {"regressor": (jnp.asarray(x[i]), jnp.asarray(y[i])), "sweep": sweep, "chain": chain}


def _fingerprint(theta0, opts: JointOptions) -> str:
    """Identifies the fit a checkpoint belongs to (start point and options)."""
    import hashlib
    flat = np.asarray(jax.flatten_util.ravel_pytree(theta0)[0], np.float64)
    return hashlib.sha256(flat.tobytes() + repr(opts).encode()).hexdigest()


def joint_fit(theta0: dict, est: ch.Estimator, data: RigData, opts: JointOptions, key,
              checkpoint: Path | None = None, progress: bool = True, stop_after: int | None = None):
    """The joint loop (see module docstring); returns (theta, history): history["steps"] the
    loss terms of every step, history["selection"] the selection scores [%] by step and
    history["chosen_step"] the step whose theta is returned.

    The chain frames come from the validation session's fit blocks; at step 0 (the start,
    e.g. the staged solution) and at every checkpoint the selection score (`selection_score`,
    on the selection blocks the loss never sees) is evaluated, and the returned theta is the
    best scored one -- so the joint fit cannot return something worse on held-out validation
    data than what it started from. With no selection frames the last theta is returned.

    checkpoint: file holding the loop's state, rewritten atomically every
    opts.checkpoint_every steps; an existing one is resumed (it must belong to the same start
    and options). stop_after: stop (as if killed) after this many steps of this call -- for
    testing the resume."""
    from tqdm import tqdm

    opt = _optimizer(opts)
    fingerprint = _fingerprint(theta0, opts)
    theta, state, start = theta0, opt.init(theta0), 0
    history = {"steps": [], "selection": [], "chosen_step": None}
    select_idx = selection_frames(data, opts.n_select)
    best = None  # (score, step, theta)
    if checkpoint is not None and Path(checkpoint).exists():
        saved = pickle.loads(Path(checkpoint).read_bytes())
        if not isinstance(saved, dict) or saved.get("fingerprint") != fingerprint:
            raise ValueError(f"{checkpoint}: checkpoint of a different fit (start point or options differ); "
                             "remove it to start afresh")
        start, theta, state, history, best = (saved[k] for k in ("step", "theta", "state", "history", "best"))
    warm: dict = {}
    chain = chain_frames(data, opts.n_chain)

    def total(th, batch, k):
        if not opts.fit_model:
            th = {**th, "model": jax.lax.stop_gradient(th["model"])}
        terms = joint_loss_terms(th, est, data, batch, k, warm)
        return sum(terms.values()), terms

    def consider(step, th):
        nonlocal best
        if len(select_idx):
            score = selection_score(th, est, data, select_idx)
            history["selection"].append({"step": step, "score": score})
            if best is None or score < best[0]:
                best = (score, step, jax.device_get(th))

    if start == 0:
        consider(0, theta)
    done = 0
    train_xy = training_set(data)
    bar = tqdm(range(start, opts.steps), desc=f"joint {data.rig}", unit="step", disable=not progress)
    for step in bar:
        batch = _batch(data, opts, key, step, train_xy, chain)
        (loss, terms), g = jax.value_and_grad(total, has_aux=True)(theta, batch, jax.random.fold_in(key, 10_000 + step))
        updates, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
        history["steps"].append({k: float(v) for k, v in terms.items()} | {"total": float(loss)})
        done += 1
        last = step + 1 == opts.steps
        killed = stop_after is not None and done >= stop_after
        if (step + 1) % opts.checkpoint_every == 0 or last:
            consider(step + 1, theta)
        bar.set_postfix(loss=f"{float(loss):.3g}", best=f"{best[0]:.3g}@{best[1]}" if best else "-")
        if checkpoint is not None and ((step + 1) % opts.checkpoint_every == 0 or last or killed):
            _atomic_write_bytes(Path(checkpoint), pickle.dumps({
                "fingerprint": fingerprint, "step": step + 1, "theta": jax.device_get(theta),
                "state": jax.device_get(state), "history": history, "best": best}))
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
