"""The inverse problem on the full model: sensed shape targets -> actuation (pressure, contact
forces) and full shape (SOFA's QPInverseProblemSolver).

Per frame, with effectors delta_e(u) (SOFA PositionEffector: sensor-point angles or positions)
and actuators lambda (SurfacePressureActuator: chamber pressure; ForcePointActuator: pad
forces), the estimator is

    lambda* = argmin_lambda  1/2 ||delta_e(u*(lambda)) - delta_target||^2 + 1/2 eps lambda^T S lambda
              s.t. lambda_j = given value for the known actuators (pressure), lo <= lambda <= hi,

solved as a sequence of QPs in W = d delta_e / d lambda = H_e K^-1 H_f^T (linearise at the current
equilibrium, QP, re-equilibrate -- Gauss-Newton with bounds) to a fixed point (`estimator`: the
loop, the QP and the result, shared with the reduced model). W comes from one factorisation of the
tangent at the converged state and one back-solve per actuator column (forward-mode derivatives
of the implicit equilibrium, batched).

S = diag(W0^T W0) with W0 the response at the undeformed state: each actuator is weighted by its
own effect on the effectors, so eps is unit-free -- the ridge relative to the data term, in the
spirit of SOFA's QPInverseProblemSolver energy term.

`estimate` takes the full Model or any other discretisation of it that has a `full` model and an
`estimate_frame` method (`reduced.ReducedModel`).
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import linsolve
from . import solver as fsolver
from .estimator import (BAD_INPUT, CONVERGED, EQUILIBRIUM_FAILED, MAX_ITERATIONS, POOR_FIT, QP_BACKENDS, QP_FAILED,
                        STATUS_NAMES, EstimateResult, InverseSpec, Status, actuation_of, gauss_newton, local_steps,
                        pinned_bounds, qp_objective_terms, readout, readout_local, regulariser_weights, residual_noise,
                        solve_box_qp, solve_box_qp_clarabel, solve_box_qp_jax, with_actuation)
from .model import Model, Params, effector_positions, full_displacement, residual, tangent_values

__all__ = ["BAD_INPUT", "CONVERGED", "EQUILIBRIUM_FAILED", "MAX_ITERATIONS", "POOR_FIT", "QP_BACKENDS", "QP_FAILED",
           "STATUS_NAMES", "EstimateResult", "InverseSpec", "Status", "actuation_of", "chord_equilibrium",
           "differentiable_estimate", "effector_response", "effector_response_jit", "estimate", "estimate_jit",
           "estimate_sequence", "estimator_objective", "gauss_newton", "local_steps", "make_spec", "pinned_bounds",
           "qp_objective_terms", "readout", "readout_local", "regulariser_weights", "residual_noise", "solve_box_qp",
           "solve_box_qp_clarabel", "solve_box_qp_jax", "validate_frame", "with_actuation"]


def effector_response(model: Model, spec: InverseSpec, params: Params, u: jax.Array, K=None):
    """(readout (m,), W (m, n_act), X (n_free, n_act)) at the equilibrium u of params:
    X = du*/dlam = K^-1 H_f^T with H_f^T = -dr/dlam (one factorisation of K(u), one back-solve
    per actuator column) and W = H_e X (H_e = d readout / du). K: the tangent's CSC data at u
    when already assembled."""
    lam0 = actuation_of(model, spec, params)
    dr = jax.jacfwd(lambda l: residual(model, u, with_actuation(model, spec, params, l)))(lam0)
    X = fsolver.tangent_solve(model, u, params, -dr, spec.newton.linear_solver, K=K)
    d, H_e = jax.linearize(lambda w: readout(model, spec, full_displacement(model, w)), u)
    return d, jax.vmap(H_e, in_axes=1, out_axes=1)(X), X



def make_spec(model: Model, params: Params, actuators, known, lower, upper, effector: str, readout_kind: str,
              *, noise: float, eps: float = 1e-6, **kw) -> InverseSpec:
    """InverseSpec with S = diag(W0^T W0) from the response at the undeformed state (params'
    material; loads zeroed). noise: the readout's RMS noise per component [rad or m] (required:
    it decides when a converged estimate is a POOR_FIT)."""
    n = len(actuators)
    if not (np.isfinite(noise) and noise > 0):
        raise ValueError(f"readout noise must be a positive RMS [rad or m], got {noise!r}")
    for name in actuators:
        if name != "pressure" and name not in model.static.pad_names:
            raise ValueError(f"actuator {name!r} is neither 'pressure' nor a pad of the model {model.static.pad_names}")
    for what, v in (("known", known), ("lower", lower), ("upper", upper)):
        if len(v) != n:
            raise ValueError(f"{what} must have one entry per actuator ({n}), got {len(v)}")
    if any(lo > hi for lo, hi in zip(lower, upper)):
        raise ValueError(f"lower bounds {lower} exceed upper bounds {upper}")
    if effector not in model.effectors:
        raise ValueError(f"effector set {effector!r} not in the model's point sets {tuple(model.effectors)}")
    spec = InverseSpec(tuple(actuators), tuple(bool(k) for k in known), tuple(map(float, lower)),
                       tuple(map(float, upper)), effector, readout_kind, float(eps), (1.0,) * n,
                       (float(params.E), float(params.scale)), float(noise), **kw)
    if sum(not k for k in spec.known) > 8 and spec.qp == "jax":
        raise ValueError("the 'jax' QP enumerates active sets: at most 8 unknown actuators")
    rest = fsolver.scale_loads(params, 0.0)
    _, W0, _ = effector_response_jit(model, spec, rest, jnp.zeros(model.static.n_free))
    S = np.sum(np.asarray(W0) ** 2, axis=0)
    if not np.all(S > 0):
        raise ValueError(f"actuators {[a for a, s in zip(actuators, S) if s <= 0]} do not move the effectors")
    return dataclasses.replace(spec, S_diag=tuple(map(float, S)))


@partial(jax.jit, static_argnums=(1,))
def effector_response_jit(model, spec, params, u):
    """`effector_response` jitted (one compile per model and spec)."""
    return effector_response(model, spec, params, u)



# ---------------------------------------------------------------- the estimator



def chord_equilibrium(model: Model, params: Params, u: jax.Array, K: jax.Array,
                      opts: fsolver.NewtonOptions, max_steps: int = 6):
    """Chord `local_steps` on the full model with the tangent K (CSC data) whose factorisation
    the linear solver keeps. Returns (u, ok) with ok when ||r|| <= opts.rtol ||f_ext||."""
    tol = opts.rtol * jnp.linalg.norm(residual(model, jnp.zeros_like(u), params))
    u, rn = local_steps(lambda w: residual(model, w, params),
                        lambda _, r: linsolve.solve(model.static, K, r, method=opts.linear_solver), u, tol, max_steps)
    return u, rn <= tol



@partial(jax.jit, static_argnums=(1,))
def estimate_jit(model: Model, spec: InverseSpec, params: Params, target, known_values, u0, lam0) -> EstimateResult:
    """One frame of the full model (jitted; see `estimate`)."""
    def equilibrate(lam, u, K_last):
        p = with_actuation(model, spec, params, lam)
        # re-equilibrate from the predicted state by chord steps on the last factorised
        # tangent (back-solves only); full Newton if they stall, then from rest (load-stepped)
        u_eq, ok_eq = chord_equilibrium(model, p, u, K_last, spec.newton)
        res = jax.lax.cond(ok_eq, lambda: fsolver.EquilibriumResult(u_eq, 0, 0.0, True, 1.0),
                           lambda: fsolver.newton_solve(model, p, u_eq, spec.newton))
        res = jax.lax.cond(res.converged, lambda: res,
                           lambda: fsolver.newton_solve(model, p, jnp.zeros_like(u), spec.newton))
        return res.u, res.converged

    def response(lam, u):
        p = with_actuation(model, spec, params, lam)
        K = tangent_values(model, u, p)
        d, W, X = effector_response(model, spec, p, u, K)
        return d, W, X, K

    lam_start = jnp.clip(lam0, *pinned_bounds(spec, known_values))
    K0 = tangent_values(model, u0, with_actuation(model, spec, params, lam_start))
    rest = readout(model, spec, jnp.zeros_like(model.nodes))
    u, lam, k, status, e = gauss_newton(spec, regulariser_weights(spec, params), target, known_values, u0, lam0, K0,
                                        rest, equilibrate, response)
    markers = effector_positions(model, full_displacement(model, u), "markers")
    return EstimateResult(lam, u, markers, e, k, status)


def _as_float_vector(x, what: str) -> np.ndarray:
    """x as a float64 array, or a ValueError naming `what` (strings, None, objects)."""
    if x is None:
        raise ValueError(f"{what} is None; pass an array of numbers (an empty one if there is none)")
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what} must be numbers, got {type(x).__name__} {x!r:.60}: {err}") from None
    return a


def validate_frame(model: Model, spec: InverseSpec, target, known_values):
    """Clear errors for a frame before it reaches the jitted estimator (type, shapes, NaN, range)."""
    m = _readout_size(model, spec)
    target = _as_float_vector(target, "targets")
    known_values = _as_float_vector(known_values, "known actuation").reshape(-1)
    n_known = sum(spec.known)
    if target.shape != (m,):
        raise ValueError(f"targets must have shape ({m},) for effector {spec.effector!r} ({spec.readout}), "
                         f"got {target.shape}")
    if known_values.shape != (n_known,):
        raise ValueError(f"known actuation must have shape ({n_known},) for "
                         f"{[a for a, k in zip(spec.actuators, spec.known) if k]}, got {known_values.shape}")
    if not np.all(np.isfinite(target)):
        raise ValueError(f"targets contain NaN or infinite values at {np.flatnonzero(~np.isfinite(target)).tolist()}")
    for a, v, lo, hi in zip([a for a, k in zip(spec.actuators, spec.known) if k], known_values,
                            np.array(spec.lower)[list(spec.known)], np.array(spec.upper)[list(spec.known)]):
        if not (lo <= v <= hi):
            raise ValueError(f"known {a} = {v:g} outside its allowed range [{lo:g}, {hi:g}] (Pa or N)")
    return target, known_values


def _check_previous(previous, n_free: int, n_act: int) -> None:
    """A warm start must be an EstimateResult of this model and spec (state and actuation sizes)."""
    if not isinstance(previous, EstimateResult):
        raise ValueError(f"previous must be an EstimateResult (the last frame's estimate) or None, "
                         f"got {type(previous).__name__}")
    if np.shape(previous.u) != (n_free,) or np.shape(previous.lam) != (n_act,):
        raise ValueError(f"previous is from another model or inverse problem: its state has shape "
                         f"{np.shape(previous.u)} and actuation {np.shape(previous.lam)}, this one "
                         f"({n_free},) and ({n_act},)")


def _readout_size(model, spec):
    k = model.effectors[spec.effector][0].shape[0]
    return k if spec.readout == "angles" else 2 * k


def estimate(model: Model, spec: InverseSpec, params: Params, target, known_values=(), previous: EstimateResult | None = None,
             check: bool = True) -> EstimateResult:
    """Estimate one frame: shape targets (m,) and known actuation -> actuation, shape.

    model: the full Model, or a `reduced.ReducedModel` of it (same spec, same result fields;
    its u is the full state V q).

    target: readout values (angles [rad] or flattened (x, z) positions [m]); known_values:
    the known actuators' values in spec order (e.g. the pressure [Pa]); previous: the last
    frame's result (warm start of u and lam). Raises ValueError on bad input (check=True:
    targets, known actuation, non-physical params, a warm start of another model); otherwise
    bad input gives status BAD_INPUT. A result whose status is not Status.CONVERGED is not an
    estimate (POOR_FIT included): the caller must look at `status`.
    """
    # the full model's frame, or another discretisation's (its own equilibrate / response)
    full, run = ((model, partial(estimate_jit, model)) if isinstance(model, Model)
                 else (model.full, model.estimate_frame))
    if check:
        target, known_values = validate_frame(full, spec, target, known_values)
        fsolver.validate_params(params)
        if previous is not None:
            _check_previous(previous, full.static.n_free, spec.n)
    params = fsolver.canonical_params(params)
    dtype = params.E.dtype
    if previous is None:
        u0, lam0 = jnp.zeros(full.static.n_free, dtype), actuation_of(full, spec, params)
    else:
        u0, lam0 = previous.u, previous.lam
    # host arrays go to jit as they are (a jnp conversion first would be one more dispatch)
    as_array = lambda x: jnp.asarray(x, dtype) if isinstance(x, jax.Array) else np.asarray(x, dtype)
    return run(spec, params, as_array(target), as_array(known_values).reshape(-1), u0, lam0)


def estimate_sequence(model, spec, params, targets, known_values, progress: bool = True) -> list[EstimateResult]:
    """Run `estimate` over frames (T, m) / (T, n_known), each warm-started from the last."""
    from tqdm import tqdm
    out, prev = [], None
    for t in tqdm(range(len(targets)), disable=not progress, desc="estimate", unit="frame"):
        prev = estimate(model, spec, params, targets[t], known_values[t], previous=prev)
        out.append(prev)
    return out


# ---------------------------------------------------------------- the differentiable estimator


def estimator_objective(model, spec, params, target, lam, u0):
    """Phi(lam) = 1/2 ||delta_e(u*(lam)) - target||^2 + 1/2 eps lam^T S lam (differentiable in
    lam, params and target through the implicit equilibrium)."""
    res = fsolver.newton_solve(model, with_actuation(model, spec, params, lam), jax.lax.stop_gradient(u0), spec.newton)
    e = readout(model, spec, full_displacement(model, res.u)) - target
    return 0.5 * e @ e + 0.5 * spec.eps * lam @ (regulariser_weights(spec, params) * lam)


def differentiable_estimate(model: Model, spec: InverseSpec, params: Params, target, known_values,
                            previous: EstimateResult | None = None):
    """(lam*, U (n_nodes, 3)) differentiable in params (E, scale, ...), targets and known values.

    The estimate itself runs without tracing derivatives; derivatives come from the exact
    optimality conditions at the converged point: on the free set F (unknown actuators not at
    a bound) grad_F Phi(lam*, theta, target) = 0, so d lam*_F = -H_FF^-1 d(grad_F Phi) with H
    the exact Hessian of Phi (second derivatives through the implicit equilibrium); known
    actuators follow their given values, bound-active ones stay (not differentiable where a
    bound is weakly active). Implemented as one Newton correction whose value is lam* and
    whose derivative is the implicit one.
    """
    sg = jax.lax.stop_gradient
    res = estimate(model, spec, sg(params), sg(target), sg(known_values), previous=previous, check=False)
    lam, U = _implicit_estimate(model, spec, params, jnp.asarray(target), jnp.asarray(known_values).reshape(-1),
                                res.u, res.lam)
    return lam, U, res


@partial(jax.jit, static_argnums=(1,))
def _implicit_estimate(model, spec, params, target, known_values, u_star, lam_star):
    sg = jax.lax.stop_gradient
    lam_star = sg(lam_star)
    lb, ub = pinned_bounds(spec, sg(known_values))
    free = ~np.array(spec.known) & (lam_star > lb) & (lam_star < ub)
    grad = lambda lam, p, t: jax.grad(estimator_objective, argnums=4)(model, spec, p, t, lam, u_star)
    H = sg(jax.jacfwd(grad)(lam_star, params, target))
    H_ff = jnp.where(free[:, None] & free[None, :], H, jnp.eye(spec.n))
    g = jnp.where(free, grad(lam_star, params, target), 0.0)
    lam = lam_star - jnp.linalg.solve(H_ff, g)
    lam = jnp.where(np.array(spec.known), pinned_bounds(spec, known_values)[0], lam)  # known: the given values
    eq = fsolver.newton_solve(model, with_actuation(model, spec, params, lam), u_star, spec.newton)
    return lam, full_displacement(model, eq.u)
