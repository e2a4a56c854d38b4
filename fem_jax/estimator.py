"""The estimator's core, for any discretisation of the body: what is estimated (InverseSpec), the
result and its status, the actuator <-> parameter and effector readout maps, the step QP and the
Gauss-Newton sequence of QPs.

A discretisation plugs in through three functions (see `gauss_newton`): equilibrate (lam, x) ->
equilibrium state, response (lam, x) -> readout, W = d readout / d lam and X = dx / dlam, and its
readout at rest. The full model's (`inverse.estimate_jit`) factorises a sparse tangent; the
reduced model's (`reduced.estimate_reduced_jit`) solves r x r dense systems. The QP per step,

    min_x 1/2 ||e + W (x - lam)||^2 + 1/2 eps x^T diag(S) x   s.t.  lb <= x <= ub,

has the known actuators pinned by lb = ub; S = diag(W0^T W0) at a reference material, scaled as W
scales with E and s (`regulariser_weights`), so eps is unit-free.

QP backends: "clarabel" (qpsolvers' Clarabel interior point, through a host callback) and
"jax" (exact enumeration of the active sets of the box-constrained QP left after the known
actuators are substituted: jittable and differentiable, for up to 8 unknown actuators).
"""
from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import solver as fsolver
from .model import Model, Params, effector_element_displacements, embedded_angles, embedded_positions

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
    batch_steps: (at most how many steps, "newton" or "chord") of the batched estimator's
    re-equilibration per Gauss-Newton iteration (`batch.equilibrium_steps`).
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
    batch_steps: tuple = (4, "newton")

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



def actuation_of(model: Model, spec: InverseSpec, params: Params) -> jax.Array:
    """The actuators' current values (n_act,) read from params."""
    vals = [params.pressure if a == "pressure" else params.forces[model.static.pad_names.index(a)]
            for a in spec.actuators]
    return jnp.stack([jnp.asarray(v, params.forces.dtype) for v in vals])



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


def pinned_bounds(spec: InverseSpec, known_values):
    """lb, ub (n_act,) with the known actuators pinned to their values (lb = ub)."""
    known = np.array(spec.known)
    vals = jnp.zeros(spec.n).at[np.flatnonzero(known)].set(known_values)
    lb = jnp.where(known, vals, jnp.asarray(spec.lower))
    ub = jnp.where(known, vals, jnp.asarray(spec.upper))
    return lb, ub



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



def gauss_newton(spec: InverseSpec, S, target, known_values, x0, lam0, aux0, rest, equilibrate, response):
    """The estimator's Gauss-Newton QP iterations from (x0, lam0), for any discretisation.

    x is the discretisation's state (full: u (n_free,); reduced: q (r,)). equilibrate(lam, x,
    aux) -> (x_eq, converged) re-equilibrates from the predicted state x (aux: what the last
    response left, e.g. the factorised tangent); response(lam, x) -> (readout (m,), W (m, n_act),
    X = dx/dlam (n, n_act), aux) at an equilibrium; rest: the readout (m,) at rest; S (n_act,)
    the regulariser's weights (`regulariser_weights`).
    Returns (x, lam, iterations, status, effector residual (m,))."""
    lb, ub = pinned_bounds(spec, known_values)
    in_range = frame_input_ok(spec, target, known_values)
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
    return x, lam, k, with_poor_fit(spec, status, e), e


def frame_input_ok(spec: InverseSpec, target, known_values):
    """True when a frame's target (m,) and known actuation (n_known,) are finite and the
    latter within the spec's bounds (else the frame is BAD_INPUT); traceable."""
    known = np.array(spec.known)
    return (jnp.all(jnp.isfinite(target)) & jnp.all(jnp.isfinite(known_values))
            & jnp.all((known_values >= jnp.asarray(spec.lower)[known]) & (known_values <= jnp.asarray(spec.upper)[known])))


def with_poor_fit(spec: InverseSpec, status, e):
    """status, with a CONVERGED frame whose effector residual e (m,) has an RMS above
    spec.poor_fit_factor x spec.noise marked POOR_FIT; traceable."""
    poor = jnp.sqrt(jnp.mean(e ** 2)) > spec.poor_fit_factor * spec.noise
    return jnp.where((status == CONVERGED) & poor, POOR_FIT, status)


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
