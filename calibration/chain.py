"""The end-to-end chain: resistances -> regressor -> shape targets -> estimate -> markers and force.

The estimator is fem_jax's (devices.strip_model / finger_model with their default meshes and
inverse problems): the strip's five well-posed pads from the sensor-point angles; the finger's
known pressure and one unknown contact force at the arm's known point from the sensor-point
positions. The finger uses one InverseSpec (one compilation) for all contact points: the
spec's pad is re-pointed per frame by swapping that pad's load weights in the model pytree
(a traced leaf, so no recompilation); its regulariser weight S stays that of the first pad,
which only rescales the tiny eps term.

Model parameters enter as a small pytree `ModelParams(log_E, log_scale)` so that gradient
descent works on log scales (both are positive and span decades); `theta` of a fit is
{"model": ModelParams, "regressor": regressor params, ...} -- an open dict, so model extensions
add their own entries.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fem_jax import devices as dv
from fem_jax import inverse as inv
from fem_jax.model import Model, effector_positions, make_params
from fem_jax.solver import canonical_params


class ModelParams(NamedTuple):
    """log_E: ln of Young's modulus [ln Pa]; log_scale: ln of the force/stiffness scale factor."""

    log_E: jax.Array
    log_scale: jax.Array


def model_params(E: float, scale: float = 1.0) -> ModelParams:
    return ModelParams(jnp.log(jnp.asarray(E, float)), jnp.log(jnp.asarray(scale, float)))


@dataclass(frozen=True, eq=False)
class Estimator:
    """A rig's estimator: the model, its inverse problem and (finger) the known contact
    points x [m] with their pad indices in the model."""

    rig: str
    model: Model
    spec: inv.InverseSpec
    pad_x: tuple = ()

    def model_for(self, pad_x: float | None) -> Model:
        """The model whose actuated pad (the spec's) sits at the contact point pad_x [m]."""
        if self.rig == "strip":
            return self.model
        k = int(np.argmin([abs(x - pad_x) for x in self.pad_x]))
        if abs(self.pad_x[k] - pad_x) > 1e-4:
            raise ValueError(f"finger: no estimator pad at x = {pad_x * 1e3:.1f} mm; pads at "
                             f"{[round(x * 1e3, 1) for x in self.pad_x]} mm")
        w = self.model.pad_weights.at[0].set(self.model.pad_weights[k])
        d = self.model.pad_dirs.at[0].set(self.model.pad_dirs[k])
        return replace(self.model, pad_weights=w, pad_dirs=d)


def make_estimator(rig: str) -> Estimator:
    if rig == "strip":
        model = dv.strip_model()
        return Estimator(rig, model, dv.strip_spec(model, make_params(model, **dv.STRIP_MATERIAL)))
    if rig == "finger":
        model = dv.finger_model()
        spec = dv.finger_spec(model, make_params(model, **dv.FINGER_MATERIAL), pad=model.static.pad_names[0])
        return Estimator(rig, model, spec, tuple(dv.FingerGeometry().pad_positions))
    raise ValueError(f"unknown rig {rig!r}")


def fem_params(est: Estimator, mp: ModelParams):
    """fem_jax Params of the estimator's model for E, scale (loads zero; nu and density as in
    devices)."""
    mat = dv.STRIP_MATERIAL if est.rig == "strip" else dv.FINGER_MATERIAL
    return make_params(est.model, E=jnp.exp(mp.log_E), nu=mat["nu"], scale=jnp.exp(mp.log_scale),
                       density=mat["density"])


# A measured pressure this far outside the estimator's range (as a fraction of the range) is
# sensor noise at its ends and is clipped into it (the sweeps read -10 Pa at rest); beyond it
# the reading is bad input, never clipped: a clipped 1 MPa would give a wrong force, status 0.
PRESSURE_NOISE_FRACTION = 0.01


def measured_pressure(est: Estimator, pressure) -> np.ndarray:
    """Measured chamber pressures [Pa] (any shape) checked against the estimator's range and
    clipped into it within PRESSURE_NOISE_FRACTION of the range; ValueError naming the frames
    that are non-finite or further out."""
    p = np.asarray(pressure, float)
    lo, hi = est.spec.lower[0], est.spec.upper[0]
    tol = PRESSURE_NOISE_FRACTION * (hi - lo)
    bad = ~np.isfinite(p) | (p < lo - tol) | (p > hi + tol)
    if np.any(bad):
        idx = np.flatnonzero(bad.ravel())
        raise ValueError(f"{est.rig}: measured pressure outside the estimator's range [{lo:g}, {hi:g}] Pa "
                         f"(+-{tol:g} Pa of sensor noise) at {idx.size} frame(s), first frame {idx[0]}: "
                         f"{p.ravel()[idx[0]]:g} Pa")
    return np.clip(p, lo, hi)


def known_values(est: Estimator, pressure) -> jnp.ndarray:
    """The known actuation (n_known,) of one frame: the finger's measured pressure [Pa]
    (checked by `measured_pressure`), nothing on the strip."""
    if est.rig == "strip":
        return jnp.zeros(0)
    return jnp.reshape(jnp.asarray(measured_pressure(est, pressure), float), (1,))


def estimate_frames(est: Estimator, mp: ModelParams, targets, pressure, pad_x, progress=False):
    """Run the estimator over frames (warm-started): targets (n, m), pressure (n,) [Pa], pad_x
    (n,) [m] contact point per frame (finger). Returns force (n,) [N] (finger: the contact force;
    strip: NaN), markers (n, n_markers, 2) [m], status (n,) (inverse.Status; POOR_FIT and every
    other non-CONVERGED frame is a failed frame). ValueError for a measured pressure out of range."""
    from tqdm import tqdm

    params = canonical_params(fem_params(est, mp))
    spec = est.spec
    n = len(targets)
    pressure = measured_pressure(est, pressure) if est.rig == "finger" else pressure
    force = np.full(n, np.nan)
    markers = np.zeros((n, est.model.effectors["markers"][0].shape[0], 2))
    status = np.zeros(n, int)
    prev = None
    for k in tqdm(range(n), disable=not progress, desc=f"estimate {est.rig}", unit="frame", leave=False):
        model = est.model_for(None if est.rig == "strip" else float(pad_x[k]))
        kv = known_values(est, pressure[k]) if est.rig == "finger" else ()
        res = inv.estimate(model, spec, params, targets[k], kv, previous=prev, check=False)
        status[k] = int(res.status)
        markers[k] = np.asarray(res.markers)[:, (0, 2)]
        if est.rig == "finger":
            force[k] = float(res.lam[1])
        prev = res if status[k] == inv.Status.CONVERGED else None
    return force, markers, status


def chain_frame(est: Estimator, mp: ModelParams, target, pressure, pad_x, previous=None):
    """Differentiable chain of one frame: (force [N] (finger) or 0, markers (n_markers, 2) [m],
    EstimateResult) -- gradients w.r.t. mp and target by implicit differentiation of the
    equilibrium and of the estimator's optimality conditions (inverse.differentiable_estimate).
    Only a frame whose res.status is Status.CONVERGED is an estimate: callers mask the others."""
    model = est.model_for(None if est.rig == "strip" else float(pad_x))
    params = fem_params(est, mp)
    kv = known_values(est, pressure)
    lam, U, res = inv.differentiable_estimate(model, est.spec, params, target, kv, previous=previous)
    force = lam[1] if est.rig == "finger" else jnp.asarray(0.0)
    return force, effector_positions(model, U, "markers")[:, (0, 2)], res


# ---------------------------------------------------------------- the reduced chain

REDUCED_SAMPLES_PER_POINT = 12  # finger: full-order training solves per contact point
REDUCED_PREDICTORS = 128        # batched estimator's predictors per inverse problem
# finger: the basis' projection and ECSW's force-fit tolerances. At the deployment
# estimator's (1e-4, 1e-4; one contact point: 28 modes, 368 points) the four points' snapshots
# need 69 modes and 897 points, 15x the arithmetic a Newton step; the reduced chain's distance
# to the full one is measured in every scoring (experiments.joint_identification)
POD_TOL, ECSW_TOL = 1e-3, 1e-3


@dataclass(frozen=True, eq=False)
class ReducedChain:
    """The estimator's reduced models for the batched chain (`fem_jax.batch`): one basis for
    the rig's whole load space (the finger: the pressure and all four contact points), and per
    contact point the ReducedModel re-pointed there, holding its predictors, with the one
    InverseSpec they share -- problems[pad_x or None] = (ReducedModel, InverseSpec)."""

    problems: dict
    train_s: float


def reduced_chain(est: Estimator, mp: ModelParams, progress: bool = False) -> ReducedChain:
    """Train the rig's reduced chain at the material mp (it serves other E and scale too: the
    body's energy is linear in E, the scale multiplies stiffness and pressure, and the batched
    estimator moves its predictors with them; the constraint layer's penalty is the inexact
    term). The strip: devices.reduced_training's box. The finger: REDUCED_SAMPLES_PER_POINT
    full-order solves at each contact point (pressure and that pad's force uniform in their
    ranges), so that one basis spans the four points' shapes."""
    import time
    from fem_jax import reduced as rd

    t = time.perf_counter()
    params = canonical_params(fem_params(est, mp))
    if est.rig == "strip":
        spec = replace(est.spec, qp="jax")
        rm = rd.build_reduced(est.model, spec, params, **dv.reduced_training("strip", spec),
                              n_predictors=REDUCED_PREDICTORS, progress=progress)
        return ReducedChain({None: (rm, spec)}, time.perf_counter() - t)
    names = list(est.model.static.pad_names)
    box = dv.finger_spec(est.model, params, pad=names[0])
    spec_all = inv.make_spec(est.model, params, ("pressure",) + tuple(names), (True,) + (False,) * len(names),
                             (0.0,) * (1 + len(names)), (box.upper[0],) + (box.upper[1],) * len(names),
                             box.effector, box.readout, noise=box.noise, eps=box.eps, qp="jax")
    rng = np.random.default_rng(0)
    n = REDUCED_SAMPLES_PER_POINT
    samples = np.zeros((n * len(names), spec_all.n))
    for k in range(len(names)):
        samples[k * n:(k + 1) * n, 0] = box.upper[0] * rng.random(n)
        samples[k * n:(k + 1) * n, 1 + k] = box.upper[1] * rng.random(n)
    base = rd.build_reduced(est.model, spec_all, params, samples=samples, pod_tol=POD_TOL, ecsw_tol=ECSW_TOL,
                            n_predictors=0,
                            progress=progress)
    # one inverse problem (the spec's pad is the model's first) re-pointed per contact point by
    # swapping that pad's projected load into the first row, as `Estimator.model_for` does on
    # the full model: one compilation serves every point
    spec = dv.finger_spec(est.model, params, pad=names[0], qp="jax")
    samples = rd.predictor_samples(spec, REDUCED_PREDICTORS)
    rms = [rd.with_predictors(replace(base, pad_r=base.pad_r.at[0].set(base.pad_r[k])), spec, params, samples, progress)
           for k in range(len(names))]
    n = min(rm.snap_q.shape[0] for rm in rms)  # equal table sizes (a sample may not converge): one compilation
    trim = lambda rm: replace(rm, snap_q=rm.snap_q[:n], snap_lam=rm.snap_lam[:n], snap_dq=rm.snap_dq[:n])
    return ReducedChain({x: (trim(rm), spec) for x, rm in zip(est.pad_x, rms)}, time.perf_counter() - t)


def estimate_frames_reduced(est: Estimator, red: ReducedChain, mp: ModelParams, targets, pressure, pad_x):
    """`estimate_frames` on the reduced chain, batched (every frame independent): force (n,) [N]
    (strip: NaN), markers (n, n_markers, 2) [m], status (n,) -- frames grouped by contact point."""
    from fem_jax import batch as bt

    params = canonical_params(fem_params(est, mp))
    targets = np.asarray(targets, float)
    n = len(targets)
    force, status = np.full(n, np.nan), np.zeros(n, int)
    markers = np.zeros((n, est.model.effectors["markers"][0].shape[0], 2))
    if est.rig == "strip":
        groups = {None: np.arange(n)}
    else:
        pressure = measured_pressure(est, pressure)
        pad_x = np.asarray(pad_x, float)
        groups = {}
        for x in red.problems:
            groups[x] = np.flatnonzero(np.abs(pad_x - x) <= 1e-4)
        missing = np.setdiff1d(np.arange(n), np.concatenate(list(groups.values())))
        if len(missing):
            raise ValueError(f"finger: no reduced problem for the contact point of {len(missing)} frame(s), first "
                             f"frame {missing[0]} at x = {1e3 * pad_x[missing[0]]:.1f} mm")
    for x, idx in groups.items():
        if not len(idx):
            continue
        rm, spec = red.problems[x]
        known = None if est.rig == "strip" else np.asarray(pressure)[idx, None]
        res = bt.estimate_batch(rm, spec, params, targets[idx], known)
        status[idx] = np.asarray(res.status)
        markers[idx] = np.asarray(res.markers)[:, :, (0, 2)]
        if est.rig == "finger":
            force[idx] = np.asarray(res.lam[:, 1])
    return force, markers, status
