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
