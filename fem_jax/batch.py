"""The reduced-order estimator batched over frames, and its implicit derivatives.

Given the material, a recording's frames are independent problems: each is the estimator of
`inverse` (Gauss-Newton sequence of box QPs in W = d readout / d lambda, to the fixed point of

    lambda* = argmin 1/2 ||delta_e(q*(lambda)) - target||^2 + 1/2 eps lambda^T S lambda
              s.t. known actuators at their values, lower <= lambda <= upper)

on a `reduced.ReducedModel`. `estimate_batch` runs all of them in one jitted call, vmapped over
chunks of frames (`lax.map` over chunks, so peak memory is one chunk's). What makes frames
independent is the predictor: the training snapshot (kept in the ReducedModel by
`reduced.build_reduced`) whose first-order readout, with the known actuators moved to their
given values, is nearest the target. No frame needs the previous one, and none starts from
the linear response (whose first step stretches the strip and bulges the finger's roof by
tens of mm).

Fixed work per iteration (under vmap a `lax.cond` runs both branches, so nothing here falls
back to a load-stepped solve): a Gauss-Newton iteration re-equilibrates the predicted state
by spec.batch_steps = (Newton, chord) steps (`equilibrium_steps`; each halved while it
lowers neither ||r|| nor the energy), takes W = J K^-1 H^T from the last factorised tangent
and solves the QP by a fixed number of primal-dual active-set iterations
(`solve_box_qp_pdas`; exact where it reports success, as its KKT check says); the next state
is the first-order prediction at the new actuation. A frame whose prediction did not reach
equilibrium backs off: half its step in lambda from its last equilibrium (a damped
Gauss-Newton: the prediction's error is second order in the step). Frames stop (masked:
their state no longer changes) when converged or failed; a chunk's loop ends when all its
frames have. A frame that did not converge keeps a non-CONVERGED `estimator.Status`; a
converged one whose effector residual RMS exceeds spec.poor_fit_factor x spec.noise is
POOR_FIT, as in `estimator.gauss_newton`.

Implicit derivatives (`implicit_batch`): from the converged point's optimality conditions,
never through the iterations. The reduced equilibrium r(q; lambda, theta) = 0 gives
dq = -K^-1 dr (`implicit_equilibrium`, a custom JVP that differentiates to any order), and on
the free set F (unknown actuators off their bounds) the stationarity grad_F Phi = 0 gives
d lambda_F = -H_FF^-1 d(grad_F Phi) with H the exact Hessian of Phi; known actuators follow
their given values and bound-active ones stay -- as `inverse.differentiable_estimate` does for
the full model.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import lu_factor, lu_solve

from . import estimator as est
from . import solver as fsolver
from .model import Params, embedded_positions
from .reduced import (ReducedModel, actuation_rhs, effector_displacements, load_energy, reduced_energy,
                      reduced_readout, reduced_residual, reduced_tangent)

# frames vmapped together. On this project's 2-core CPU vmapping frames does not pay: a
# frame's work is the reduced tangent's arithmetic and memory traffic, and a chunk's loop runs
# until its slowest frame stops. At 1 a chunk the frame function is mapped itself, not a vmap
# of one frame (whose batched while loops, selects and batched LAPACK calls halved the strip's
# rate). On an accelerator raise it
DEFAULT_CHUNK = 1
# XLA's CPU runtime (jax 0.10.2) deadlocks in the reverse pass of `implicit_batch` at 128
# frames a chunk (100 works): the implicit pass never vmaps more than this
MAX_IMPLICIT_CHUNK = 64
_RUNNING = -1


SETTLE_STEPS = 30  # Newton steps that settle the snapshots under a dead load (`snapshot_table`)


class SnapshotTable(NamedTuple):
    """The reduced model's predictors at one material (k reduced equilibria): q (k, r) states,
    lam (k, n_act) [Pa, N] the actuation that holds them at this material, dq (k, r, n_act)
    dq/dlam, readout (k, m) [rad or m], W (k, m, n_act) d readout / d lam."""

    q: jax.Array
    lam: jax.Array
    dq: jax.Array
    readout: jax.Array
    W: jax.Array


class FrameState(NamedTuple):
    """One frame's Gauss-Newton state: q (r,) the state to equilibrate next (a prediction
    while running, the equilibrium once stopped) at lam (n_act,) [Pa, N]; q_eq, lam_eq, X_eq
    (r, n_act) the last equilibrium reached and its dq/dlam, which a step that fails to
    equilibrate backs towards; iterations; status (-1 while running, else a
    `estimator.Status`); e (m,) the effector residual at the last equilibrium [rad or m]."""

    q: jax.Array
    lam: jax.Array
    q_eq: jax.Array
    lam_eq: jax.Array
    X_eq: jax.Array
    iterations: jax.Array
    status: jax.Array
    e: jax.Array


# ---------------------------------------------------------------- predictor


def load_scale(spec: est.InverseSpec, params: Params, material) -> jax.Array:
    """c (n_act,) [-] with lambda(params) = c lambda(material) for the same equilibrium shape:
    equilibria depend on the pressure through p / E and on pad forces through f / (s E)
    (exact but for the constraint layer's penalty and gravity). material: (E [Pa], scale)."""
    pressure = np.array([a == "pressure" for a in spec.actuators])
    return jnp.where(pressure, params.E / material[0], params.E * params.scale / (material[0] * material[1]))


def snapshot_table(rm: ReducedModel, spec: est.InverseSpec, params: Params) -> SnapshotTable:
    """The ReducedModel's predictors moved to params' material (`load_scale`) and, under a dead
    load (gravity), settled into equilibrium with it, with their readouts and W (computed once
    per batch, shared by its frames)."""
    if rm.snap_q.shape[0] == 0:
        raise ValueError("the reduced model keeps no predictors (build it with reduced.build_reduced, or add "
                         "them with reduced.with_predictors)")
    if rm.snap_lam.shape[1] != spec.n:
        raise ValueError(f"the reduced model was trained for {rm.snap_lam.shape[1]} actuators, the spec has "
                         f"{spec.n} {spec.actuators}")
    c = load_scale(spec, params, rm.snap_material)
    lam, dq = rm.snap_lam * c, rm.snap_dq / c
    floor = _load_floor(rm, spec, params)

    def settle(q, l):  # one snapshot re-equilibrated under the dead load, and its dq/dlam there
        p = est.with_actuation(rm.full, spec, params, l)
        q, _, lu = equilibrium_steps(rm, p, q, _equilibrium_tol(rm, spec, p, floor), SETTLE_STEPS, "newton")
        return q, -lu_solve(lu, actuation_rhs(rm, spec, p, q))

    # the snapshots hold no gravity: under a dead load (a tilted mount) they are no equilibria,
    # and a slender body's sag (the strip at 2 deg: ~8 Newton steps from rest) is more than a
    # frame's step budget -- predicted from them, every frame failed; settled here once a batch
    q, dq = jax.lax.cond(jnp.any(params.density * params.gravity != 0),
                         lambda: jax.vmap(settle)(rm.snap_q, lam), lambda: (rm.snap_q, dq))
    read = lambda q: reduced_readout(rm, spec, q)
    J = jax.vmap(jax.jacfwd(read))(q)  # (k, m, r)
    return SnapshotTable(q, lam, dq, jax.vmap(read)(q), jnp.einsum("kmr,krn->kmn", J, dq))


def predict(table: SnapshotTable, spec: est.InverseSpec, target, known_values):
    """(j, lam (n_act,)): the snapshot whose first-order readout with the known actuators at
    known_values is nearest target (the size of that move counts against a snapshot too: its
    second-order error is the predictor's), and its actuation with the known actuators moved."""
    idx = np.flatnonzero(np.array(spec.known))
    lam = table.lam.at[:, idx].set(known_values)
    move = jnp.einsum("kmn,kn->km", table.W, lam - table.lam)  # non-zero on the known actuators only
    dist = jnp.linalg.norm(table.readout + move - target, axis=1) + jnp.linalg.norm(move, axis=1)
    j = jnp.argmin(dist)
    return j, lam[j]


# ---------------------------------------------------------------- one frame


def solve_box_qp_pdas(P, q, lb, ub, iters: int | None = None):
    """min 1/2 x^T P x + q^T x s.t. lb <= x <= ub (P symmetric positive definite; lb = ub
    pins a component) by a primal-dual active-set method with at most `iters` iterations
    (default n + 2; it stops when the active set repeats): a free component that violates a
    bound becomes active, an active one whose multiplier has the wrong sign becomes free, and
    each iteration solves the stationarity on the free set. One n x n solve an iteration instead of the 3^n of
    `inverse.solve_box_qp_jax`'s enumeration (which vmap runs whatever its fast path finds).
    Returns (x, ok): ok when x satisfies the KKT conditions, so that it is the minimiser."""
    n = q.shape[0]
    iters = n + 2 if iters is None else iters
    pinned = lb == ub
    scale = jnp.max(jnp.abs(q)) + jnp.max(jnp.abs(P)) * jnp.max(jnp.abs(jnp.where(jnp.isfinite(ub), ub, 0.0))) + 1e-300
    btol = 1e-10 * (1.0 + jnp.maximum(jnp.abs(jnp.where(jnp.isfinite(lb), lb, 0.0)),
                                      jnp.abs(jnp.where(jnp.isfinite(ub), ub, 0.0))))

    def solve(at_lo, at_hi):
        free = ~(at_lo | at_hi | pinned)
        fixed = jnp.where(free, 0.0, jnp.where(at_hi, ub, lb))
        M = jnp.where(free[:, None] & free[None, :], P, jnp.eye(n))
        x = jnp.linalg.solve(M, jnp.where(free, -(q + P @ fixed), fixed))
        return x, P @ x + q, free

    def body(c):
        at_lo, at_hi, _, k = c
        x, g, free = solve(at_lo, at_hi)
        new_lo = (free & (x < lb)) | (at_lo & (g >= 0))
        new_hi = (free & (x > ub)) | (at_hi & (g <= 0))
        new_lo, new_hi = new_lo & ~pinned, new_hi & ~pinned & ~new_lo
        return new_lo, new_hi, jnp.any(new_lo != at_lo) | jnp.any(new_hi != at_hi), k + 1

    # an unchanged active set is the iteration's fixed point: stopping there gives what the
    # remaining iterations would (most frames stop after one or two of the n + 2)
    none = jnp.zeros(n, bool)
    at_lo, at_hi, _, _ = jax.lax.while_loop(lambda c: c[2] & (c[3] < iters), body, (none, none, True, 0))
    x, g, free = solve(at_lo, at_hi)
    gtol = 1e-9 * scale
    ok = (jnp.all(x >= lb - btol) & jnp.all(x <= ub + btol) & jnp.all(jnp.where(at_lo, g >= -gtol, True))
          & jnp.all(jnp.where(at_hi, g <= gtol, True)) & jnp.all(jnp.isfinite(x)))
    return jnp.clip(x, lb, ub), ok


def equilibrium_steps(rm: ReducedModel, params: Params, q, tol, max_steps: int, tangent: str):
    """Steps q <- q - alpha K^-1 r(q) from the predicted state q until ||r|| <= tol or
    max_steps: on a fresh tangent each (tangent "newton") or on the one at the prediction
    ("chord": a residual and a back-solve a step). A step is taken if it lowers the energy or
    ||r|| (far from equilibrium the slender strip's residual norm grows along a good Newton
    step; near it the energy's change is round-off), else alpha halves. Chord steps stall on
    the slender strip far from equilibrium (its tangent turns with the rotation); on the
    finger, whose tangent costs ~1 ms at 28 modes and 368 points, they can save time.
    Under vmap the loop runs until the chunk's last frame stops (the others' state is kept).
    No tangent is factored after the step that reaches tol (unless vmapped, `lax.cond` runs
    one branch): a Gauss-Newton iteration that one step re-equilibrates costs one tangent, not
    two. Returns (q, ||r(q)||, the factorised tangent (LU, piv) the last step was taken on: at q
    itself when no step was needed, else O(|last step|) away -- for "newton" the one at the
    point the last step started from)."""
    if tangent not in ("newton", "chord"):
        raise ValueError(f"unknown tangent update {tangent!r}; 'newton' or 'chord'")
    energy = lambda z: reduced_energy(rm, z, params)
    factor = lambda z: lu_factor(reduced_tangent(rm, z, params))

    def body(c):
        q, r, rn, en, alpha, lu, k = c
        qn = q - alpha * lu_solve(lu, r)
        rr, enn = reduced_residual(rm, qn, params), energy(qn)
        rnn = jnp.linalg.norm(rr)
        better = jnp.isfinite(rnn) & jnp.isfinite(enn) & ((rnn < rn) | (enn < en))  # False for NaN
        q, r, rn, en = (jnp.where(better, a, b) for a, b in ((qn, q), (rr, r), (rnn, rn), (enn, en)))
        if tangent == "newton":  # a rejected step leaves q, and its tangent, as they were
            lu = jax.lax.cond(better & (rn > tol), lambda: factor(q), lambda: lu)
        return q, r, rn, en, jnp.where(better, 1.0, 0.5 * alpha), lu, k + 1

    r = reduced_residual(rm, q, params)
    init = (q, r, jnp.linalg.norm(r), energy(q), jnp.ones((), q.dtype), factor(q), 0)
    q, _, rn, _, _, lu, _ = jax.lax.while_loop(lambda c: (c[2] > tol) & (c[6] < max_steps), body, init)
    return q, rn, lu


def _equilibrium_tol(rm, spec, params, load_floor):
    """rtol x ||f_ext|| (the body's forces vanish at q = 0) with a floor for unloaded frames."""
    f_ext = jnp.linalg.norm(jax.grad(load_energy, argnums=1)(rm, jnp.zeros(rm.V.shape[1]), params))
    return spec.newton.rtol * jnp.maximum(f_ext, load_floor)


def qp_step(spec, S, W, e, lam, lb, ub):
    """(lam_qp (n_act,), ok): the Gauss-Newton step's box QP at actuation lam with effector
    residual e (m,) and W (m, n_act), known actuators exactly at their values."""
    P, qv = est.qp_objective_terms(spec, W, e, lam, S)
    lam_qp, ok = solve_box_qp_pdas(P, qv, lb, ub)
    return jnp.where(np.array(spec.known), lb, lam_qp), ok


def gn_step(rm, spec, params, S, target, lb, ub, tol, load_floor, s: FrameState) -> FrameState:
    """One Gauss-Newton iteration of a frame (see the module docstring)."""
    p = est.with_actuation(rm.full, spec, params, s.lam)
    eq_tol = _equilibrium_tol(rm, spec, p, load_floor)
    q, rn, lu = equilibrium_steps(rm, p, s.q, eq_tol, *spec.batch_steps)
    eq_ok = rn <= eq_tol
    # W on the last factorised tangent (the one the last step started on: off by
    # O(|q - prediction|), the second-order error of the last prediction, which vanishes at the
    # fixed point, so the converged point is the exact one: its last correction is below
    # tolerance; at q itself when the prediction needed no step)
    Xq = -lu_solve(lu, actuation_rhs(rm, spec, p, q))
    read = lambda z: reduced_readout(rm, spec, z)
    e = read(q) - target
    W = jax.jacfwd(read)(q) @ Xq
    lam_qp, ok = qp_step(spec, S, W, e, s.lam, lb, ub)
    step = jnp.linalg.norm(W @ (lam_qp - s.lam))
    last = s.iterations + 1 >= spec.max_gn_iters
    status = jnp.where(~jnp.isfinite(rn), est.EQUILIBRIUM_FAILED,
                       jnp.where(~eq_ok, jnp.where(last, est.EQUILIBRIUM_FAILED, _RUNNING),
                                 jnp.where(~ok, est.QP_FAILED,
                                           jnp.where(step <= tol, est.CONVERGED,
                                                     jnp.where(last, est.MAX_ITERATIONS, _RUNNING)))))
    # a frame in equilibrium takes the QP step from there and predicts the next state to first
    # order; one whose prediction did not equilibrate backs off: half its last step in lam
    # from the last equilibrium (the prediction's error is second order in the step), or, with
    # no step to halve (the predictor itself), more Newton from where the steps stopped
    take = eq_ok & (status == _RUNNING)
    back = ~eq_ok & (status == _RUNNING)
    half = s.lam_eq + 0.5 * (s.lam - s.lam_eq)
    can_halve = jnp.any(s.lam != s.lam_eq)
    lam_next = jnp.where(take, lam_qp, jnp.where(back, half, s.lam))
    q_next = jnp.where(take, q + Xq @ (lam_qp - s.lam),
                       jnp.where(back & can_halve, s.q_eq + s.X_eq @ (half - s.lam_eq), q))
    return FrameState(q_next, lam_next, jnp.where(take, q, s.q_eq), jnp.where(take, s.lam, s.lam_eq),
                      jnp.where(take, Xq, s.X_eq), s.iterations + 1, status, e)


def estimate_frame(rm: ReducedModel, spec: est.InverseSpec, params: Params, S, table: SnapshotTable, rest,
                   load_floor, target, known_values) -> FrameState:
    """One frame from its snapshot predictor to convergence (traceable, vmappable). S
    (n_act,) `inverse.regulariser_weights`; rest (m,) the readout at rest; load_floor [N]:
    the smallest ||f_ext|| the equilibrium tolerance is relative to."""
    lb, ub = est.pinned_bounds(spec, known_values)
    in_range = est.frame_input_ok(spec, target, known_values)
    tol = spec.gn_rtol * (jnp.linalg.norm(target - rest) + 1e-9)
    j, lam0 = predict(table, spec, target, known_values)
    lam0 = jnp.clip(lam0, lb, ub)
    # the first Gauss-Newton step from the table: the snapshot is an equilibrium whose readout
    # and W are known, so the first QP needs no solve (its first-order move to lam0 included)
    d0 = lam0 - table.lam[j]
    lam1, ok = qp_step(spec, S, table.W[j], table.readout[j] + table.W[j] @ d0 - target, lam0, lb, ub)
    lam1 = jnp.where(ok, lam1, lam0)
    init = FrameState(table.q[j] + table.dq[j] @ (lam1 - table.lam[j]), lam1, table.q[j], table.lam[j], table.dq[j],
                      jnp.ones((), jnp.int32), jnp.where(in_range, _RUNNING, est.BAD_INPUT),
                      jnp.full(rest.shape, jnp.nan))
    step = partial(gn_step, rm, spec, params, S, target, lb, ub, tol, load_floor)
    s = jax.lax.while_loop(lambda s: s.status == _RUNNING, step, init)
    return s._replace(status=est.with_poor_fit(spec, s.status, s.e))


# ---------------------------------------------------------------- the batch


def _chunked(fn, chunk: int, *arrays, remat: bool = False):
    """fn over the frames of arrays (T, ...): vmapped over chunks of `chunk` frames by lax.map
    (the last chunk padded with copies of the first frame), and, when JAX sees several
    devices, the frames sharded over them (`jax.shard_map` over a one-axis mesh "frames"; each
    device maps its own chunks). Outputs (T, ...). remat: recompute each vmapped chunk in the
    reverse pass instead of storing its intermediates (memory: one chunk's); at one frame a
    chunk they are kept (recomputing them cost the strip's gradient 1.5x)."""
    T = arrays[0].shape[0]
    devices = jax.devices()
    n_dev = len(devices) if T >= len(devices) else 1
    per_dev = -(-T // n_dev)
    chunk = max(1, min(chunk, per_dev))
    n = -(-per_dev // chunk)
    pad = n_dev * n * chunk - T
    xs = [jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]) for a in arrays]
    vmapped = lambda c: jax.vmap(fn)(*c)
    vmapped = jax.checkpoint(vmapped) if remat else vmapped

    def local(*a):  # one device's frames (per_dev padded to n chunks)
        if chunk == 1:  # the frame function itself mapped (DEFAULT_CHUNK)
            return jax.lax.map(lambda c: fn(*c), a)
        out = jax.lax.map(vmapped, tuple(x.reshape((n, chunk) + x.shape[1:]) for x in a))
        return jax.tree_util.tree_map(lambda y: y.reshape((n * chunk,) + y.shape[2:]), out)

    if n_dev > 1:
        spec = jax.sharding.PartitionSpec("frames")
        local = jax.shard_map(local, mesh=jax.sharding.Mesh(np.array(devices[:n_dev]), ("frames",)),
                              in_specs=spec, out_specs=spec, check_vma=False)
    return jax.tree_util.tree_map(lambda y: y[:T], local(*xs))


def _load_floor(rm, spec, params):
    """||f_ext|| of the unknown actuators at 1e-6 of their largest bound [N]: the floor of the
    equilibrium tolerance for frames with (nearly) no load."""
    big = jnp.where(np.array(spec.known), 0.0, 1e-6 * jnp.maximum(jnp.abs(jnp.asarray(spec.lower)),
                                                                  jnp.abs(jnp.asarray(spec.upper))))
    p = est.with_actuation(rm.full, spec, params, big)
    return jnp.linalg.norm(jax.grad(load_energy, argnums=1)(rm, jnp.zeros(rm.V.shape[1]), p)) + 1e-300


@partial(jax.jit, static_argnames=("spec", "chunk"))
def _estimate_batch_jit(rm, spec, params, targets, known_values, chunk):
    S = est.regulariser_weights(spec, params)
    table = snapshot_table(rm, spec, params)
    rest = reduced_readout(rm, spec, jnp.zeros(rm.V.shape[1]))
    floor = _load_floor(rm, spec, params)

    def frame(target, kv):
        s = estimate_frame(rm, spec, params, S, table, rest, floor, target, kv)
        markers = embedded_positions(rm.full, "markers", effector_displacements(rm, s.q, "markers"))
        return est.EstimateResult(s.lam, rm.V @ s.q, markers, s.e, s.iterations, s.status)

    return _chunked(frame, chunk, targets, known_values)


def _check_batch(rm, spec, targets, known_values):
    full = rm.full
    k = full.effectors[spec.effector][0].shape[0]
    m = k if spec.readout == "angles" else 2 * k
    n_known = sum(spec.known)
    targets = np.asarray(targets, np.float64)
    if targets.ndim != 2 or targets.shape[1] != m or not len(targets):
        raise ValueError(f"targets must have shape (T, {m}) with T >= 1 for effector {spec.effector!r} "
                         f"({spec.readout}), got {targets.shape}")
    known_values = np.zeros((len(targets), 0)) if known_values is None else np.asarray(known_values, np.float64)
    if known_values.shape != (len(targets), n_known):
        raise ValueError(f"known actuation must have shape ({len(targets)}, {n_known}) for "
                         f"{[a for a, kn in zip(spec.actuators, spec.known) if kn]}, got {known_values.shape}")
    if sum(not kn for kn in spec.known) > 8:
        raise ValueError("the batched estimator's QP enumerates active sets: at most 8 unknown actuators")
    return targets, known_values


def estimate_batch(rm: ReducedModel, spec: est.InverseSpec, params: Params, targets, known_values=None,
                   chunk: int = DEFAULT_CHUNK, check: bool = True) -> est.EstimateResult:
    """Estimate T independent frames on the reduced model in one jitted call.

    targets (T, m): readouts (angles [rad] or flattened (x, z) positions [m]); known_values
    (T, n_known): the known actuators' values in spec order (e.g. the pressure [Pa]; None when
    there are none); params: one material for all frames; chunk: frames vmapped together
    (peak memory grows with it). Returns an `inverse.EstimateResult` whose fields have a
    leading axis T; a frame whose status is not Status.CONVERGED is not an estimate (bad
    input, non-finite or out-of-range, gives BAD_INPUT for that frame only). The QP is
    `solve_box_qp_pdas` whatever spec.qp says. check=False skips the host-side checks (inside a trace).
    """
    if check:
        targets, known_values = _check_batch(rm, spec, targets, known_values)
        fsolver.validate_params(params)
        params = fsolver.canonical_params(params)
    dtype = params.E.dtype
    return _estimate_batch_jit(rm, spec, params, jnp.asarray(targets, dtype),
                               jnp.asarray(known_values, dtype).reshape(len(targets), -1), chunk)


# ---------------------------------------------------------------- implicit derivatives


@jax.custom_jvp
def implicit_equilibrium(rm: ReducedModel, params: Params, q_star: jax.Array) -> jax.Array:
    """q_star (r,), a converged reduced equilibrium of params, with the implicit derivative
    dq = -K^-1 (dr/dparams) dparams (to any order: the rule calls this function again).
    Derivatives with respect to the model's arrays and q_star are not propagated."""
    return q_star


@implicit_equilibrium.defjvp
def _implicit_equilibrium_jvp(primals, tangents):
    rm, params, q_star = primals
    _, dparams, _ = tangents
    q = implicit_equilibrium(rm, params, q_star)
    dr = jax.jvp(lambda p: reduced_residual(rm, q, p), (params,), (dparams,))[1]
    return q, -jnp.linalg.solve(reduced_tangent(rm, q, params), dr)


def estimator_objective(rm: ReducedModel, spec: est.InverseSpec, params: Params, target, lam, q_star):
    """Phi(lam) = 1/2 ||delta_e(q*(lam)) - target||^2 + 1/2 eps lam^T S lam on the reduced
    model, q* through `implicit_equilibrium` at the converged q_star."""
    q = implicit_equilibrium(rm, est.with_actuation(rm.full, spec, params, lam), q_star)
    e = reduced_readout(rm, spec, q) - target
    return 0.5 * e @ e + 0.5 * spec.eps * lam @ (est.regulariser_weights(spec, params) * lam)


def implicit_frame(rm: ReducedModel, spec: est.InverseSpec, params: Params, target, known_values, q_star,
                   lam_star, ok):
    """(lam (n_act,), markers (k, 3)) of a converged frame (q_star, lam_star), as one Newton
    correction of the optimality conditions whose value is the estimate and whose derivative
    (in params, target, known_values) is the implicit one. ok False (a frame that is not an
    estimate): NaN outputs, computed from a safe point so that no NaN reaches a gradient."""
    sg = jax.lax.stop_gradient
    known = np.array(spec.known)
    q_star = jnp.where(ok, sg(q_star), 0.0)
    lb, ub = est.pinned_bounds(spec, sg(known_values))
    lam_star = jnp.where(ok, sg(lam_star), jnp.clip(0.0, lb, ub))
    free = ~known & (lam_star > lb) & (lam_star < ub)
    grad = lambda lam, p, t: jax.grad(estimator_objective, argnums=4)(rm, spec, p, t, lam, q_star)
    H = sg(jax.jacfwd(grad)(lam_star, params, target))
    H_ff = jnp.where(free[:, None] & free[None, :], H, jnp.eye(spec.n))
    # the correction is taken with the known actuators at their (differentiable) values: the
    # free ones then follow a known one's change, -H_FF^-1 H_Fk dk (taken at lam_star, they
    # stayed put: a pressure's time offset had the wrong sign in the diagnosis, session 25)
    lam_in = jnp.where(known, est.pinned_bounds(spec, known_values)[0], lam_star)
    g = jnp.where(free, grad(lam_in, params, target), 0.0)
    lam = lam_in - jnp.linalg.solve(H_ff, g)
    q = implicit_equilibrium(rm, est.with_actuation(rm.full, spec, params, lam), q_star)
    markers = embedded_positions(rm.full, "markers", effector_displacements(rm, q, "markers"))
    return jnp.where(ok, lam, jnp.nan), jnp.where(ok, markers, jnp.nan)


def implicit_batch(rm: ReducedModel, spec: est.InverseSpec, params: Params, targets, known_values,
                   result: est.EstimateResult, chunk: int = DEFAULT_CHUNK):
    """(lam (T, n_act) [Pa, N], markers (T, k, 3) [m]) of a batch's converged estimates
    `result` (from `estimate_batch` at the same inputs), differentiable in params (E, scale,
    ...), targets (T, m) and known_values (T, n_known) by `implicit_frame`. Frames whose status
    is not CONVERGED give NaN (mask them out of a loss with jnp.where on result.status).
    Vmapped chunks (chunk > 1) are rematerialised in the reverse pass, so its memory is one
    chunk's; one frame a chunk keeps every frame's intermediates instead (`_chunked`; README
    gives the peak memory)."""
    T = targets.shape[0]
    known_values = jnp.asarray(known_values).reshape(T, -1)
    q_star = result.u @ rm.V  # V orthonormal: u = V q
    ok = result.status == est.CONVERGED
    frame = lambda t, kv, q, lam, o: implicit_frame(rm, spec, params, t, kv, q, lam, o)
    return _chunked(frame, min(chunk, MAX_IMPLICIT_CHUNK), targets, known_values, q_star, result.lam, ok, remat=True)


def differentiable_estimate_batch(rm: ReducedModel, spec: est.InverseSpec, params: Params, targets, known_values,
                                  chunk: int = DEFAULT_CHUNK):
    """(lam (T, n_act), markers (T, k, 3), result): `estimate_batch` (run without tracing
    derivatives) then `implicit_batch` -- differentiable in params, targets and known values.
    Traceable (no host checks): call it inside jit / grad."""
    sg = jax.lax.stop_gradient
    targets = jnp.asarray(targets)
    known_values = jnp.asarray(known_values).reshape(targets.shape[0], -1)
    res = estimate_batch(rm, spec, sg(params), sg(targets), sg(known_values), chunk=chunk, check=False)
    lam, markers = implicit_batch(rm, spec, params, targets, known_values, res, chunk)
    return lam, markers, res
