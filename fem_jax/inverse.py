"""The inverse problem: sensed shape targets -> actuation (pressure, contact forces) and full shape.

Per frame, with effectors delta_e(u) (SOFA PositionEffector: sensor-point angles or positions)
and actuators lambda (SurfacePressureActuator: chamber pressure; ForcePointActuator: pad
forces), the estimator is

    lambda* = argmin_lambda  1/2 ||delta_e(u*(lambda)) - delta_target||^2 + 1/2 eps lambda^T S lambda
              s.t. lambda_j = given value for the known actuators (pressure), lo <= lambda <= hi,

solved as a sequence of QPs in W = d delta_e / d lambda = H_e K^-1 H_f^T (linearise at the current
equilibrium, QP, re-equilibrate -- Gauss-Newton with bounds) to a fixed point. W comes from one
factorisation of the tangent at the converged state and one back-solve per actuator column
(forward-mode derivatives of the implicit equilibrium, batched).

S = diag(W0^T W0) with W0 the response at the undeformed state: each actuator is weighted by its
own effect on the effectors, so eps is unit-free -- the ridge relative to the data term, in the
spirit of SOFA's QPInverseProblemSolver energy term.

QP backends: "clarabel" (qpsolvers' Clarabel interior point, through a host callback) and
"jax" (exact enumeration of the active sets of the box-constrained QP left after the known
actuators are substituted: jittable and differentiable, for up to 8 unknown actuators).
"""
from __future__ import annotations

import dataclasses
import enum
import itertools
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import linsolve
from . import solver as fsolver
from .model import (Model, Params, effector_element_displacements, effector_positions, embedded_angles,
                    embedded_positions, full_displacement, residual, tangent_values)

QP_BACKENDS = ("clarabel", "jax")


class Status(enum.IntEnum):
    """Outcome of an estimate (EstimateResult.status). Only CONVERGED is an estimate; a
    POOR_FIT frame converged to the best actuation the bounds allow, yet its effector
    residual is far above the readout noise (an impossible target: a shape the actuators
    cannot make, or a force beyond its bound) -- sitting on a bound alone is normal."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    QP_FAILED = 2
    EQUILIBRIUM_FAILED = 3
    BAD_INPUT = 4
    POOR_FIT = 5

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]


_STATUS_MESSAGES = {
    Status.CONVERGED: "converged",
    Status.MAX_ITERATIONS: "max Gauss-Newton iterations",
    Status.QP_FAILED: "QP infeasible or failed",
    Status.EQUILIBRIUM_FAILED: "equilibrium did not converge",
    Status.BAD_INPUT: "non-finite targets or known actuation out of range",
    Status.POOR_FIT: "converged, but the effector residual is far above the readout noise (impossible target)",
}
STATUS_NAMES = {int(s): s.message for s in Status}
# the bare names, for callers that compare codes
CONVERGED, MAX_ITERATIONS, QP_FAILED, EQUILIBRIUM_FAILED, BAD_INPUT, POOR_FIT = (int(s) for s in Status)


@dataclass(frozen=True, eq=False)
class InverseSpec:
    """What is estimated and from what (static: hashed by identity, one compile per spec).

    actuators: names, in lambda order: "pressure" and/or pad names of the model.
    known: per actuator, True when its value is given each frame (an equality).
    lower, upper: bounds per actuator [Pa or N] (a known value outside them is bad input).
    effector: point set read by the sensor; readout: "angles" (bending-plane tangent angle
    [rad], strip) or "positions" (x and z of each point [m], finger).
    eps: unit-free regularisation weight; S_diag: (n_act,) diag(W0^T W0) (from `make_spec`) at
    the reference material S_ref = (E [Pa], scale) it was computed at; the QP uses
    `regulariser_weights`, which follows E and the scale as W does.
    noise: the readout's noise, an RMS per component [rad or m] (the device's, or estimated from
    residuals on data with `residual_noise`); a converged frame whose effector residual RMS
    exceeds poor_fit_factor x noise is POOR_FIT.
    gn_rtol: converged when the predicted effector change of a step is below gn_rtol x
    (||target - rest readout|| + 1e-9); max_gn_iters; qp: backend name.
    """

    actuators: tuple
    known: tuple
    lower: tuple
    upper: tuple
    effector: str
    readout: str
    eps: float
    S_diag: tuple
    S_ref: tuple
    noise: float
    poor_fit_factor: float = 5.0
    gn_rtol: float = 1e-6
    max_gn_iters: int = 20
    qp: str = "clarabel"
    newton: fsolver.NewtonOptions = fsolver.NewtonOptions()

    @property
    def n(self) -> int:
        return len(self.actuators)


class EstimateResult(NamedTuple):
    """One frame: lam (n_act,) [Pa, N]; u (n_free,) [m]; markers (k, 3) [m] (all marker
    positions); effector_residual (m,) readout minus target; iterations (Gauss-Newton);
    status (see STATUS_NAMES)."""

    lam: jax.Array
    u: jax.Array
    markers: jax.Array
    effector_residual: jax.Array
    iterations: jax.Array
    status: jax.Array


# ---------------------------------------------------------------- actuation <-> parameters


def with_actuation(model: Model, spec: InverseSpec, params: Params, lam: jax.Array) -> Params:
    """Params with the actuators' values lam (n_act,) written into pressure / pad forces."""
    forces = params.forces
    pressure = params.pressure
    for j, name in enumerate(spec.actuators):
        if name == "pressure":
            pressure = lam[j]
        else:
            forces = forces.at[model.static.pad_names.index(name)].set(lam[j])
    return params._replace(pressure=pressure, forces=forces)


def readout(model: Model, spec: InverseSpec, U: jax.Array) -> jax.Array:
    """Effector vector (m,) of the nodal displacement U (n_nodes, 3): angles [rad] or the
    bending-plane (x, z) positions [m] of the effector points, flattened point by point."""
    return readout_local(model, spec, effector_element_displacements(model, U, spec.effector))


def readout_local(model: Model, spec: InverseSpec, ue: jax.Array) -> jax.Array:
    """`readout` from the effector points' element displacements ue (k, n_en, 3) [m]."""
    if spec.readout == "angles":
        return embedded_angles(model, spec.effector, ue)
    if spec.readout == "positions":
        return embedded_positions(model, spec.effector, ue)[:, (0, 2)].ravel()
    raise ValueError(f"unknown readout {spec.readout!r}; 'angles' or 'positions'")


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


def actuation_of(model: Model, spec: InverseSpec, params: Params) -> jax.Array:
    """The actuators' current values (n_act,) read from params."""
    vals = [params.pressure if a == "pressure" else params.forces[model.static.pad_names.index(a)]
            for a in spec.actuators]
    return jnp.stack([jnp.asarray(v, params.forces.dtype) for v in vals])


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
    _, W0, _ = _response_jit(model, spec, rest, jnp.zeros(model.static.n_free))
    S = np.sum(np.asarray(W0) ** 2, axis=0)
    if not np.all(S > 0):
        raise ValueError(f"actuators {[a for a, s in zip(actuators, S) if s <= 0]} do not move the effectors")
    return dataclasses.replace(spec, S_diag=tuple(map(float, S)))


@partial(jax.jit, static_argnums=(1,))
def _response_jit(model, spec, params, u):
    return effector_response(model, spec, params, u)


# ---------------------------------------------------------------- the QP


def regulariser_weights(spec: InverseSpec, params: Params) -> jax.Array:
    """S (n_act,) of the regulariser eps lam^T diag(S) lam at params' material. Equilibria depend on
    the pressure through p / E and on pad forces through f / (s E) (the strain energy is linear in
    E, and the scale multiplies stiffness and pressure), so W's pressure column scales as 1 / E and
    a pad's as 1 / (s E): S follows them, and the estimate in normalised loads is the same for
    every E and s (exactly so, not only at the reference material)."""
    E_ref, s_ref = spec.S_ref
    pressure = np.array([a == "pressure" for a in spec.actuators])
    ratio = jnp.where(pressure, E_ref / params.E, E_ref * s_ref / (params.E * params.scale))
    return jnp.asarray(spec.S_diag) * ratio ** 2


def qp_objective_terms(spec: InverseSpec, W, e, lam, S):
    """P (n, n), q (n,) of the step QP in the absolute actuation x:
    1/2 ||e + W (x - lam)||^2 + 1/2 eps x^T diag(S) x = 1/2 x^T P x + q^T x + const
    (S from `regulariser_weights`)."""
    P = W.T @ W + spec.eps * jnp.diag(S)
    q = W.T @ (e - W @ lam)
    return P, q


def solve_box_qp_jax(P, q, lb, ub):
    """min 1/2 x^T P x + q^T x s.t. lb <= x <= ub (P symmetric positive definite, n <= 8;
    lb = ub fixes a component; infinite bounds allowed). Exact: every pattern of
    lower / free / upper components gives a candidate (the stationary point on that face);
    the feasible candidate of least objective is the minimiser of the convex QP.
    Returns (x, ok); ok is False when no candidate is feasible."""
    n = q.shape[0]
    patterns = np.array(list(itertools.product((0, 1, 2), repeat=n)), dtype=np.int32)  # 0 lo, 1 free, 2 up
    scale = jnp.maximum(jnp.max(jnp.abs(jnp.where(jnp.isfinite(lb), lb, 0.0))),
                        jnp.max(jnp.abs(jnp.where(jnp.isfinite(ub), ub, 0.0)))) + 1.0

    def candidate(pat):
        free = pat == 1
        fixed = jnp.where(pat == 0, lb, ub)
        finite = jnp.all(free | jnp.isfinite(fixed))
        fixed = jnp.where(free, 0.0, jnp.where(jnp.isfinite(fixed), fixed, 0.0))
        M = jnp.where(free[:, None] & free[None, :], P, jnp.eye(n))
        rhs = jnp.where(free, -(q + P @ fixed), fixed)
        x = jnp.linalg.solve(M, rhs)
        tol = 1e-10 * scale
        feasible = finite & jnp.all(x >= lb - tol) & jnp.all(x <= ub + tol) & jnp.all(jnp.isfinite(x))
        return x, feasible, 0.5 * x @ P @ x + q @ x

    def enumerate_faces():
        xs, feasible, obj = jax.vmap(candidate)(jnp.asarray(patterns))
        best = jnp.argmin(jnp.where(feasible, obj, jnp.inf))
        return jnp.clip(xs[best], lb, ub), feasible[best]

    # the usual frame has no active bound: the stationary point with only the pinned (lb = ub)
    # components fixed is then feasible and, the QP being convex, the minimiser -- skip the
    # 3^n enumeration
    x, feasible, _ = candidate(jnp.where(lb == ub, 0, 1).astype(jnp.int32))
    return jax.lax.cond(feasible, lambda: (jnp.clip(x, lb, ub), feasible), enumerate_faces)


def _clarabel_host(P, q, lb, ub):
    import qpsolvers
    import scipy.sparse as sp
    P, q, lb, ub = (np.asarray(a, float) for a in (P, q, lb, ub))
    n = len(q)
    # the QP is badly scaled in SI units (P ~ 1e-6 m^2/N^2, Pa next to N): Clarabel's gap and
    # feasibility tolerances are absolute-ish, so solve it in y = x / D with unit diagonal and
    # a unit objective scale -- the same minimiser, to the interior point's full accuracy
    D = 1.0 / np.sqrt(np.maximum(np.diag(P), 1e-300))
    Ps = D[:, None] * P * D[None, :]
    c = np.max(np.abs(Ps))
    Ps, qs = 0.5 * (Ps + Ps.T) / c, D * q / c
    lo, hi = lb / D, ub / D
    fixed = lb == ub
    A = sp.csc_matrix(np.eye(n)[fixed]) if fixed.any() else None
    b = lo[fixed] if fixed.any() else None
    lo, hi = np.where(fixed, -np.inf, lo), np.where(fixed, np.inf, hi)
    y = qpsolvers.solve_qp(sp.csc_matrix(Ps), qs, A=A, b=b, lb=lo, ub=hi, solver="clarabel",
                           tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, verbose=False)
    if y is None or not np.all(np.isfinite(y)):
        return np.full(n, np.nan), np.array(False)
    # polish: an interior point stops ~1e-7 (scaled) inside an active bound; take its active
    # set and solve the free components exactly, as the optimality conditions state them
    y = np.asarray(y, float)
    at_lo, at_hi = (y - np.where(fixed, lb / D, lo) < 1e-6), (np.where(fixed, ub / D, hi) - y < 1e-6)
    x = np.clip(D * y, lb, ub)
    xa = np.where(at_lo | fixed, lb, np.where(at_hi, ub, 0.0))
    free = ~(at_lo | at_hi | fixed)
    if free.any():
        xa[free] = np.linalg.solve(P[np.ix_(free, free)], -(q[free] + P[np.ix_(free, ~free)] @ xa[~free]))
    g = P @ xa + q  # multipliers' signs: the polished point must satisfy the KKT conditions
    kkt = (np.all(xa >= lb - 1e-12 * (1 + np.abs(lb))) and np.all(xa <= ub + 1e-12 * (1 + np.abs(ub)))
           and np.all(g[at_lo & ~fixed] >= -1e-9 * np.abs(q).max()) and np.all(g[at_hi & ~fixed] <= 1e-9 * np.abs(q).max()))
    return (np.clip(xa, lb, ub) if kkt else x), np.array(True)


def solve_box_qp_clarabel(P, q, lb, ub):
    """The same QP through qpsolvers' Clarabel backend (host callback); (x, ok)."""
    out = (jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct((), bool))
    return jax.pure_callback(_clarabel_host, out, P, q, lb, ub, vmap_method="sequential")


def solve_box_qp(P, q, lb, ub, backend: str):
    if backend == "clarabel":
        return solve_box_qp_clarabel(P, q, lb, ub)
    if backend == "jax":
        return solve_box_qp_jax(P, q, lb, ub)
    raise ValueError(f"unknown QP backend {backend!r}; choose one of {QP_BACKENDS}")


def _bounds(spec: InverseSpec, known_values):
    """lb, ub (n_act,) with the known actuators pinned to their values (lb = ub)."""
    known = np.array(spec.known)
    vals = jnp.zeros(spec.n).at[np.flatnonzero(known)].set(known_values)
    lb = jnp.where(known, vals, jnp.asarray(spec.lower))
    ub = jnp.where(known, vals, jnp.asarray(spec.upper))
    return lb, ub


# ---------------------------------------------------------------- the estimator


def local_steps(residual_fn, solve_fn, u, tol, max_steps: int = 6):
    """Undamped steps u <- u - solve_fn(u, r(u)) from a close (predicted) state, while each
    halves the residual: chord steps when solve_fn applies a kept factorisation (a residual
    and a back-solve each; worth it while that tangent is still representative -- the slender
    strip's changes too fast), Newton steps when it solves with the tangent at u. The steps
    stop at the first that fails to halve ||r|| and the best point is returned for the
    globalised Newton loop to finish. Returns (u, ||r(u)||)."""
    def cond(c):
        _, rn, _, k, contracting = c
        return (rn > tol) & (k < max_steps) & contracting

    def body(c):
        u, rn, r, k, _ = c
        un = u - solve_fn(u, r)
        rr = residual_fn(un)
        rnn = jnp.linalg.norm(rr)
        better = rnn <= 0.5 * rn  # finite and contracting
        return (jnp.where(better, un, u), jnp.where(better, rnn, rn), jnp.where(better, rr, r), k + 1, better)

    r0 = residual_fn(u)
    u, rn, _, _, _ = jax.lax.while_loop(cond, body, (u, jnp.linalg.norm(r0), r0, 0, jnp.isfinite(jnp.linalg.norm(r0))))
    return u, rn


def chord_equilibrium(model: Model, params: Params, u: jax.Array, K: jax.Array,
                      opts: fsolver.NewtonOptions, max_steps: int = 6):
    """Chord `local_steps` on the full model with the tangent K (CSC data) whose factorisation
    the linear solver keeps. Returns (u, ok) with ok when ||r|| <= opts.rtol ||f_ext||."""
    tol = opts.rtol * jnp.linalg.norm(residual(model, jnp.zeros_like(u), params))
    u, rn = local_steps(lambda w: residual(model, w, params),
                        lambda _, r: linsolve.solve(model.static, K, r, method=opts.linear_solver), u, tol, max_steps)
    return u, rn <= tol


def gauss_newton(spec: InverseSpec, S, target, known_values, x0, lam0, aux0, rest, equilibrate, response):
    """The estimator's Gauss-Newton QP iterations from (x0, lam0), for any discretisation.

    x is the discretisation's state (full: u (n_free,); reduced: q (r,)). equilibrate(lam, x,
    aux) -> (x_eq, converged) re-equilibrates from the predicted state x (aux: what the last
    response left, e.g. the factorised tangent); response(lam, x) -> (readout (m,), W (m, n_act),
    X = dx/dlam (n, n_act), aux) at an equilibrium; rest: the readout (m,) at rest; S (n_act,)
    the regulariser's weights (`regulariser_weights`).
    Returns (x, lam, iterations, status, effector residual (m,))."""
    lb, ub = _bounds(spec, known_values)
    in_range = jnp.all(jnp.isfinite(target)) & jnp.all(jnp.isfinite(known_values)) & jnp.all(
        (known_values >= jnp.asarray(spec.lower)[np.array(spec.known)]) &
        (known_values <= jnp.asarray(spec.upper)[np.array(spec.known)]))
    tol = spec.gn_rtol * (jnp.linalg.norm(target - rest) + 1e-9)

    def body(c):
        x, lam, k, status, _, aux = c
        x_eq, converged = equilibrate(lam, x, aux)
        d, W, X, aux = response(lam, x_eq)
        e = d - target
        P, q = qp_objective_terms(spec, W, e, lam, S)
        lam_qp, ok = solve_box_qp(P, q, lb, ub, spec.qp)
        lam_qp = jnp.where(np.array(spec.known), lb, lam_qp)  # equalities exactly (an interior point meets them to ~1e-12)
        step = jnp.linalg.norm(W @ (lam_qp - lam))
        status = jnp.where(~converged, EQUILIBRIUM_FAILED,
                           jnp.where(~ok, QP_FAILED, jnp.where(step <= tol, CONVERGED,
                                                               jnp.where(k + 1 >= spec.max_gn_iters, MAX_ITERATIONS, -1))))
        # only a running frame takes the QP step (a stopped one keeps lam with its
        # equilibrium); the next equilibrium starts from the first-order prediction
        running = status == -1
        lam_next = jnp.where(running, lam_qp, lam)
        x_next = jnp.where(running, x_eq + X @ (lam_qp - lam), x_eq)
        return x_next, lam_next, k + 1, status, e, aux

    init = (x0, jnp.clip(lam0, lb, ub), 0, jnp.where(in_range, -1, BAD_INPUT), jnp.full(rest.shape[0], jnp.nan), aux0)
    x, lam, k, status, e, _ = jax.lax.while_loop(lambda c: c[3] == -1, body, init)
    # the converged lam satisfies the QP's fixed point: its equilibrium x and residual e match
    poor = jnp.sqrt(jnp.mean(e ** 2)) > spec.poor_fit_factor * spec.noise
    status = jnp.where((status == CONVERGED) & poor, POOR_FIT, status)
    return x, lam, k, status, e


def residual_noise(effector_residuals) -> float:
    """The readout noise [rad or m] estimated from effector residuals (n_frames, m) of
    converged estimates on data: the median of the per-frame RMS (robust to the few frames
    that are poor fits themselves). Use it as an InverseSpec's `noise`."""
    e = np.asarray(effector_residuals, float)
    if e.ndim != 2 or not len(e):
        raise ValueError(f"effector residuals must have shape (n_frames, m) with n_frames > 0, got {e.shape}")
    e = e[np.all(np.isfinite(e), axis=1)]
    if not len(e):
        raise ValueError("no finite effector residual to estimate the readout noise from")
    return float(np.median(np.sqrt(np.mean(e ** 2, axis=1))))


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

    lam_start = jnp.clip(lam0, *_bounds(spec, known_values))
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
    from .reduced import ReducedModel, estimate_reduced_jit
    full = model.full if isinstance(model, ReducedModel) else model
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
    run = estimate_reduced_jit if isinstance(model, ReducedModel) else estimate_jit
    # host arrays go to jit as they are (a jnp conversion first would be one more dispatch)
    as_array = lambda x: jnp.asarray(x, dtype) if isinstance(x, jax.Array) else np.asarray(x, dtype)
    return run(model, spec, params, as_array(target), as_array(known_values).reshape(-1), u0, lam0)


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
    lb, ub = _bounds(spec, sg(known_values))
    free = ~np.array(spec.known) & (lam_star > lb) & (lam_star < ub)
    grad = lambda lam, p, t: jax.grad(estimator_objective, argnums=4)(model, spec, p, t, lam, u_star)
    H = sg(jax.jacfwd(grad)(lam_star, params, target))
    H_ff = jnp.where(free[:, None] & free[None, :], H, jnp.eye(spec.n))
    g = jnp.where(free, grad(lam_star, params, target), 0.0)
    lam = lam_star - jnp.linalg.solve(H_ff, g)
    lam = jnp.where(np.array(spec.known), _bounds(spec, known_values)[0], lam)  # known: the given values
    eq = fsolver.newton_solve(model, with_actuation(model, spec, params, lam), u_star, spec.newton)
    return lam, full_displacement(model, eq.u)
