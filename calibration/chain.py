"""The end-to-end chain: resistances -> regressor -> shape targets -> estimate -> markers and force.

The estimator is fem_jax's for a device file (fem_jax.devices: its mesh, material and inverse
problem), e.g. the strip's five well-posed pads from the sensor-point angles, or the finger's
known pressure and one unknown contact force at the arm's known point from the sensor-point
positions. A device whose contact is "one" a frame (the finger) uses one InverseSpec (one
compilation) for all its contact points: the spec's pad is re-pointed per frame by swapping
that pad's load weights in the model pytree (a traced leaf, so no recompilation); its
regulariser weight S stays that of the first pad, which only rescales the tiny eps term.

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
from fem_jax.model import Model, effector_positions, embedded_positions, full_displacement
from fem_jax.solver import canonical_params, equilibrium


class ModelParams(NamedTuple):
    """log_E: ln of Young's modulus [ln Pa]; log_scale: ln of the force/stiffness scale factor."""

    log_E: jax.Array
    log_scale: jax.Array


def model_params(E: float, scale: float = 1.0) -> ModelParams:
    return ModelParams(jnp.log(jnp.asarray(E, float)), jnp.log(jnp.asarray(scale, float)))


@dataclass(frozen=True, eq=False)
class Estimator:
    """A device's estimator: the device, its model, its inverse problem and (contact "one" a
    frame) the contact points' x [m], in the order of device.contact_pads."""

    device: dv.Device
    model: Model
    spec: inv.InverseSpec
    pad_x: tuple = ()

    @property
    def rig(self) -> str:
        return self.device.id

    @property
    def moving_contact(self) -> bool:
        """One contact a frame at a known point (the spec's pad re-pointed per frame)."""
        return self.device.contact == "one"

    @property
    def n_known(self) -> int:
        return sum(self.spec.known)

    def model_for(self, pad_x: float | None) -> Model:
        """The model whose actuated pad (the spec's) sits at the contact point pad_x [m]."""
        if not self.moving_contact:
            return self.model
        k = int(np.argmin([abs(x - pad_x) for x in self.pad_x]))
        if abs(self.pad_x[k] - pad_x) > 1e-4:
            raise ValueError(f"{self.rig}: no estimator pad at x = {pad_x * 1e3:.1f} mm; pads at "
                             f"{[round(x * 1e3, 1) for x in self.pad_x]} mm")
        names = self.model.static.pad_names
        j, k = names.index(self.spec.actuators[self.n_known]), names.index(self.device.contact_pads[k])
        w = self.model.pad_weights.at[j].set(self.model.pad_weights[k])
        d = self.model.pad_dirs.at[j].set(self.model.pad_dirs[k])
        return replace(self.model, pad_weights=w, pad_dirs=d)


def make_estimator(device: str | dv.Device, **mesh_options) -> Estimator:
    """The estimator of a device (a Device, a shipped id or a .toml path): its default mesh
    (mesh_options: `fem_jax.devices.device_mesh`'s, e.g. refine=2) and inverse problem (contact
    "one": the spec at its first contact pad, re-pointed per frame)."""
    dev = device if isinstance(device, dv.Device) else dv.load(device)
    model = dv.device_model(dev, **mesh_options)
    params = dv.device_params(model, dev)
    if dev.contact == "all":
        return Estimator(dev, model, dv.device_spec(model, dev, params))
    spec = dv.device_spec(model, dev, params, pads=dev.contact_pads[0])
    return Estimator(dev, model, spec, tuple(float(dev.pad_position(p)[0]) for p in dev.contact_pads))


def fem_params(est: Estimator, mp: ModelParams):
    """fem_jax Params of the estimator's model for E, scale (loads zero; nu and density the
    device's)."""
    return dv.device_params(est.model, est.device, E=jnp.exp(mp.log_E), scale=jnp.exp(mp.log_scale))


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
    """The known actuation (n_known,) of one frame: the measured chamber pressure [Pa] (checked
    by `measured_pressure`) of a device with one, else nothing."""
    if not est.device.has_pressure:
        return jnp.zeros(0)
    return jnp.reshape(jnp.asarray(measured_pressure(est, pressure), float), (1,))


def estimate_frames(est: Estimator, mp: ModelParams, targets, pressure, pad_x, progress=False,
                    red: "ReducedChain | None" = None):
    """Run the estimator over frames (warm-started): targets (n, m), pressure (n,) [Pa], pad_x
    (n,) [m] contact point per frame (contact "one"). Returns force (n,) [N] (contact "one": the
    contact force; else NaN), markers (n, n_markers, 2) [m], status (n,) (inverse.Status; POOR_FIT and every
    other non-CONVERGED frame is a failed frame). ValueError for a measured pressure out of range.
    red: run the frames on this reduced chain instead, batched (`estimate_frames_reduced`)."""
    from tqdm import tqdm

    if red is not None:
        return estimate_frames_reduced(est, red, mp, targets, pressure, pad_x)
    params = canonical_params(fem_params(est, mp))
    spec = est.spec
    n = len(targets)
    pressure = measured_pressure(est, pressure) if est.device.has_pressure else pressure
    force = np.full(n, np.nan)
    markers = np.zeros((n, est.model.effectors["markers"][0].shape[0], 2))
    status = np.zeros(n, int)
    prev = None
    for k in tqdm(range(n), disable=not progress, desc=f"estimate {est.rig}", unit="frame", leave=False):
        model = est.model_for(float(pad_x[k]) if est.moving_contact else None)
        kv = known_values(est, pressure[k]) if est.device.has_pressure else ()
        res = inv.estimate(model, spec, params, targets[k], kv, previous=prev, check=False)
        status[k] = int(res.status)
        markers[k] = np.asarray(res.markers)[:, (0, 2)]
        if est.moving_contact:
            force[k] = float(res.lam[est.n_known])
        prev = res if status[k] == inv.Status.CONVERGED else None
    return force, markers, status


def forward_markers(est: Estimator, mp: ModelParams, pressure, u0=None, red: "ReducedChain | None" = None):
    """The forward model at chamber pressure [Pa] and no contact load: (markers (n_markers, 2) [m],
    EquilibriumResult), differentiable in mp (implicitly). red: on this reduced chain (its
    result.u is then the reduced coordinates q, the warm start u0 too; markers NaN when the
    reduced Newton did not converge) -- the pressure's shapes are in every contact point's basis."""
    p = fem_params(est, mp)._replace(pressure=jnp.asarray(pressure, float))
    if red is None:
        res = equilibrium(est.model, p, u0=u0)
        return effector_positions(est.model, full_displacement(est.model, res.u), "markers")[:, (0, 2)], res
    from fem_jax import batch as bt
    from fem_jax import reduced as rd

    rm = next(iter(red.problems.values()))[0]
    res = rd.reduced_equilibrium(rm, jax.lax.stop_gradient(canonical_params(p)), u0)
    q = bt.implicit_equilibrium(rm, canonical_params(p), res.u)
    markers = embedded_positions(est.model, "markers", rd.effector_displacements(rm, q, "markers"))[:, (0, 2)]
    return jnp.where(res.converged, markers, jnp.nan), res


def chain_frame(est: Estimator, mp: ModelParams, target, pressure, pad_x, previous=None):
    """Differentiable chain of one frame: (force [N] (contact "one") or 0, markers (n_markers, 2) [m],
    EstimateResult) -- gradients w.r.t. mp and target by implicit differentiation of the
    equilibrium and of the estimator's optimality conditions (inverse.differentiable_estimate).
    Only a frame whose res.status is Status.CONVERGED is an estimate: callers mask the others."""
    model = est.model_for(float(pad_x) if est.moving_contact else None)
    params = fem_params(est, mp)
    kv = known_values(est, pressure)
    lam, U, res = inv.differentiable_estimate(model, est.spec, params, target, kv, previous=previous)
    force = lam[est.n_known] if est.moving_contact else jnp.asarray(0.0)
    return force, effector_positions(model, U, "markers")[:, (0, 2)], res


# ---------------------------------------------------------------- the reduced chain

REDUCED_SAMPLES_PER_POINT = 12  # finger: full-order training solves per contact point
REDUCED_PREDICTORS = 128        # batched estimator's predictors per inverse problem


@dataclass(frozen=True, eq=False)
class ReducedChain:
    """The estimator's reduced models for the batched chain (`fem_jax.batch`): the rig's
    ReducedModel with its predictors and InverseSpec, per contact point of a device whose contact
    moves (the finger: one model per point, each on its own basis) -- problems[pad_x or None] =
    (ReducedModel, InverseSpec)."""

    problems: dict
    train_s: float


def chain_problems(est: Estimator, mp: ModelParams):
    """What `reduced_chain` trains: (params, spec, options, {contact point x [m] or None: (full
    model with its pad there, file name stem)}), each problem's fingerprint taken from these
    (`fem_jax.reduced.fingerprint`)."""
    params = canonical_params(fem_params(est, mp))
    name = f"chain_{est.device.id}"
    spec = replace(est.spec, qp="jax")
    opts = dv.reduced_training(est.device) | dict(n_predictors=REDUCED_PREDICTORS)
    if est.moving_contact:
        opts |= dict(n_samples=REDUCED_SAMPLES_PER_POINT)
        points = {x: (est.model_for(x), f"{name}_{pad}") for x, pad in zip(est.pad_x, est.device.contact_pads)}
    else:
        points = {None: (est.model, name)}
    return params, spec, opts, points


def reduced_chain(est: Estimator, mp: ModelParams, progress: bool = False, cache=None,
                  use_shipped: bool = True) -> ReducedChain:
    """Train the device's reduced chain at the material mp (it serves other E and scale too: the
    body's energy is linear in E, the scale multiplies stiffness and pressure, and the batched
    estimator moves its predictors with them; the constraint layer's penalty is the inexact
    term), at the device file's [reduced] tolerances. Contact "all" (the strip): the device
    file's [reduced] box. Contact "one" (the finger): per contact point a reduced model of the
    estimator's model with its pad there (`Estimator.model_for`), trained on
    REDUCED_SAMPLES_PER_POINT full-order solves (the pressure, if any, and that pad's force
    uniform in their ranges). One basis for all four points would need 15 modes at 1e-3 and
    miss the force budget (1.8 % of 5 N on the bellows finger), or many more modes at 1e-4.
    cache: a directory where each problem is kept under the fingerprint of what it was trained
    from (`fem_jax.reduced.cached_reduced`, which looks in the shipped models of meshes/reduced/
    first unless use_shipped is False, as a benchmark of the training wants; None: nothing
    saved). train_s [s]: the time to train or read them. Several problems are padded to one
    shape (`fem_jax.reduced.common_shape`, exact)."""
    import time
    from fem_jax import reduced as rd

    t = time.perf_counter()
    params, spec, opts, points = chain_problems(est, mp)
    shipped = rd.SHIPPED_REDUCED_DIR if use_shipped else None
    rms = [rd.cached_reduced(cache, key, model, spec, params, opts,
                             lambda: rd.build_reduced(model, spec, params, **opts, progress=progress), shipped)
           for model, key in points.values()]
    # one shape for all points: every batched function compiles once, not once per point
    rms = rd.common_shape(rms, params) if len(rms) > 1 else rms
    return ReducedChain({x: (rm, spec) for x, rm in zip(points, rms)}, time.perf_counter() - t)


# an estimator with more free DOFs than this calibrates and is scored on the reduced chain
# (`chain_engine`): the bellows finger's 39,663 take ~5 s a full-order solve, a chain frame several
REDUCED_ABOVE_DOFS = 10_000


def chain_engine(est: Estimator, choice: str = "auto") -> str:
    """"full" or "reduced": the chain a device is calibrated, scored and diagnosed on. auto: the
    reduced chain (`reduced_chain`, trained on the estimator's own mesh) when that mesh has more
    than REDUCED_ABOVE_DOFS free DOFs, where the full chain's frame-by-frame solves are too slow
    to fit on; below it the full chain, which is then the reference."""
    if choice not in ("auto", "full", "reduced"):
        raise ValueError(f"chain: {choice!r} is not one of auto, full, reduced")
    if choice != "auto":
        return choice
    return "reduced" if est.model.static.n_free > REDUCED_ABOVE_DOFS else "full"


def contact_groups(est: Estimator, red: ReducedChain, pad_x, n: int) -> list:
    """The frames of each reduced problem: [(its contact point x [m] or None, frame indices)],
    non-empty groups only, covering all n frames (pad_x (n,) [m]: each frame's contact point;
    ignored unless the contact moves; NaN: no contact in that frame's session, as in a pressure
    sweep). ValueError naming the first frame at a point the chain has no problem for."""
    if not est.moving_contact:
        return [(None, np.arange(n))]
    pad_x = np.asarray(pad_x, float)
    # a frame without contact goes to the first point's problem: every point's basis holds the
    # pressure's shapes (as `forward_markers` uses), and its pad force is estimated (near zero)
    free = next(iter(red.problems))
    groups = [(x, np.flatnonzero((np.abs(pad_x - x) <= 1e-4) | (np.isnan(pad_x) & (x == free))))
              for x in red.problems]
    missing = np.setdiff1d(np.arange(n), np.concatenate([g for _, g in groups]))
    if len(missing):
        raise ValueError(f"{est.rig}: no reduced problem for the contact point of {len(missing)} frame(s), first "
                         f"frame {missing[0]} at x = {1e3 * pad_x[missing[0]]:.1f} mm")
    return [(x, g) for x, g in groups if len(g)]


def estimate_frames_reduced(est: Estimator, red: ReducedChain, mp: ModelParams, targets, pressure, pad_x):
    """`estimate_frames` on the reduced chain, batched (every frame independent): force (n,) [N]
    (contact "all": NaN), markers (n, n_markers, 2) [m], status (n,) -- frames grouped by contact point."""
    from fem_jax import batch as bt

    params = canonical_params(fem_params(est, mp))
    targets = np.asarray(targets, float)
    n = len(targets)
    force, status = np.full(n, np.nan), np.zeros(n, int)
    markers = np.zeros((n, est.model.effectors["markers"][0].shape[0], 2))
    if est.device.has_pressure:
        pressure = measured_pressure(est, pressure)
    for x, idx in contact_groups(est, red, pad_x, n):
        rm, spec = red.problems[x]
        known = np.asarray(pressure)[idx, None] if est.device.has_pressure else None
        res = bt.estimate_batch(rm, spec, params, targets[idx], known)
        status[idx] = np.asarray(res.status)
        markers[idx] = np.asarray(res.markers)[:, :, (0, 2)]
        if est.moving_contact:
            force[idx] = np.asarray(res.lam[:, est.n_known])
    return force, markers, status
