"""Newton equilibrium with line search and adaptive load stepping, and its implicit gradient.

`equilibrium(model, params)` is jit-compiled once per model (mesh): parameters and loads are
traced, so changing them never recompiles. The whole Newton loop runs inside one
`lax.while_loop`; each linear solve goes to the selected backend (`linsolve`).

Gradients are implicit: at the converged state u*(theta), r(u*, theta) = 0, so
dL/dtheta = -a^T dr/dtheta with K^T a = dL/du* -- one adjoint solve with the tangent at the
solution and one vector-Jacobian product of the residual, never differentiation through the
iterations (SOFA has no counterpart; optimistix's implicit adjoint is the model).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import linsolve
from .model import Model, Params, energy, full_displacement, residual, tangent_values


class NewtonOptions(NamedTuple):
    """Static solver settings (hashable; part of the compile key).

    rtol: converged when ||r|| <= rtol * ||f_ext|| (f_ext = load vector at u = 0, pressure
    included) [-]; stall_rtol: also converged when ||r|| <= stall_rtol * ||f_ext|| and a
    Newton step no longer halves it (round-off floor); max_iters: total Newton iterations over all load steps; max_step_iters:
    iterations before a load step is halved; line_search_steps: step halvings tried;
    min_step_length: a line-search step shorter than this halves the load increment instead;
    initial_load_step: first load increment [-]; min_load_step: smallest load increment
    before giving up [-]; linear_solver: backend name.
    """

    rtol: float = 1e-8
    stall_rtol: float = 1e-6
    max_iters: int = 200
    max_step_iters: int = 30
    line_search_steps: int = 8
    min_step_length: float = 0.0
    initial_load_step: float = 0.25
    min_load_step: float = 1.0 / 64
    linear_solver: str = "superlu"


class EquilibriumResult(NamedTuple):
    """u (n_free,) [m]; iterations (linear solves); residual_norm [N]; converged (bool);
    load_factor reached (1 when converged) [-]."""

    u: jax.Array
    iterations: jax.Array
    residual_norm: jax.Array
    converged: jax.Array
    load_factor: jax.Array


def scale_loads(params: Params, t) -> Params:
    """Params with every load (pressure, pad forces, gravity) multiplied by t."""
    return params._replace(pressure=t * params.pressure, forces=t * params.forces, gravity=t * params.gravity)


def _newton(model: Model, params: Params, u0: jax.Array, opts: NewtonOptions) -> EquilibriumResult:
    dtype = u0.dtype
    ref = jnp.linalg.norm(residual(model, jnp.zeros_like(u0), params))
    tol = opts.rtol * ref

    def finite_energy(u, p):
        e = energy(model, u, p)
        return jnp.where(jnp.isfinite(e), e, jnp.inf)

    def newton_step(u, p, r):
        """One Newton step with a backtracking (Armijo) line search on the energy.
        Returns the new iterate and the accepted step length."""
        K = tangent_values(model, u, p)
        du = linsolve.solve(model.static, K, -r, method=opts.linear_solver)
        e0 = finite_energy(u, p)
        slope = jnp.dot(r, du)  # directional derivative of Pi along du (negative for descent)
        slack = 1e-11 * jnp.abs(e0)  # energy round-off: do not reject steps that only fail by it

        def cond(c):
            alpha, e, k = c
            return (e > e0 + 1e-4 * alpha * slope + slack) & (k < opts.line_search_steps)

        def body(c):
            alpha, _, k = c
            alpha = 0.5 * alpha
            return alpha, finite_energy(u + alpha * du, p), k + 1

        alpha, e, _ = jax.lax.while_loop(cond, body, (jnp.ones((), dtype), finite_energy(u + du, p), 0))
        ok = jnp.all(jnp.isfinite(du)) & jnp.isfinite(e)
        return jnp.where(ok, u + alpha * du, jnp.full_like(u, jnp.nan)), jnp.where(ok, alpha, 0.0)

    def predict(u_acc, t_acc, u_prev, t_prev, t_next):
        """Secant predictor along the load path (zero slope on the first step)."""
        span = t_acc - t_prev
        slope = jnp.where(span > 0, (t_next - t_acc) / jnp.where(span > 0, span, 1.0), 0.0)
        return u_acc + slope * (u_acc - u_prev)

    # carry: u, (u, t) accepted, (u, t) accepted before, dt, iterations in step, total, |r|, status
    RUNNING, CONVERGED, FAILED = 0, 1, 2

    def body(c):
        u, u_acc, t_acc, u_prev, t_prev, dt, k, n, rn_prev, status = c
        t = jnp.minimum(t_acc + dt, 1.0)
        p = scale_loads(params, t)
        r = residual(model, u, p)
        rn = jnp.linalg.norm(r)
        stalled = (k > 0) & (rn <= opts.stall_rtol * ref * t) & (rn > 0.5 * rn_prev)
        ok = (rn <= tol * t) | stalled
        bad = (~jnp.isfinite(rn)) | (k >= opts.max_step_iters)

        def accept(_):
            done = t >= 1.0
            ndt = jnp.where(done, dt, jnp.minimum(2.0 * dt, 1.0 - t))
            un = predict(u, t, u_acc, t_acc, jnp.minimum(t + ndt, 1.0))
            return un, u, t, u_acc, t_acc, ndt, 0, n, jnp.inf * rn, jnp.where(done, CONVERGED, RUNNING)

        def cut(_):
            ndt = 0.5 * dt
            st = jnp.where(ndt < opts.min_load_step, FAILED, RUNNING)
            un = predict(u_acc, t_acc, u_prev, t_prev, t_acc + ndt)
            return un, u_acc, t_acc, u_prev, t_prev, ndt, 0, n, jnp.inf * rn, st

        def step(_):
            un, alpha = newton_step(u, p, r)
            # a heavily damped step means the load increment is too large for Newton's
            # linearisation (typical of slender bodies rotating): retry a smaller increment
            give_up = (alpha < opts.min_step_length) & (dt > opts.min_load_step)
            kk = jnp.where(give_up, opts.max_step_iters, k + 1)
            st = jnp.where(n + 1 >= opts.max_iters, FAILED, RUNNING)
            return un, u_acc, t_acc, u_prev, t_prev, dt, kk, n + 1, rn, st

        branch = jnp.where(ok, 0, jnp.where(bad, 1, 2))
        return jax.lax.switch(branch, (accept, cut, step), None)

    zero = jnp.zeros((), dtype)
    dt0 = jnp.asarray(opts.initial_load_step, dtype)
    init = (u0, u0, zero, u0, zero, dt0, 0, 0, jnp.inf * jnp.ones((), dtype), RUNNING)
    # a zero load is solved by u = 0 exactly
    init = jax.lax.cond(ref == 0, lambda c: (jnp.zeros_like(u0),) * 2 + (jnp.ones((), dtype),) + c[3:9]
                        + (CONVERGED,), lambda c: c, init)
    u, u_acc, t_acc, _, _, _, _, n, rn, status = jax.lax.while_loop(lambda c: c[-1] == RUNNING, body, init)
    converged = status == CONVERGED
    return EquilibriumResult(jnp.where(converged, u, u_acc), n, rn, converged, t_acc)


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def _solve(model: Model, params: Params, u0: jax.Array, opts: NewtonOptions) -> EquilibriumResult:
    return _newton(model, params, u0, opts)


def _solve_fwd(model, params, u0, opts):
    res = _newton(model, params, u0, opts)
    return res, (model, params, res.u)


def _zero_cotangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, dtype=jax.dtypes.float0)


def _solve_bwd(opts, saved, g):
    model, params, u = saved
    K = tangent_values(model, u, params)
    a = linsolve.solve(model.static, K, g.u, transpose=True, method=opts.linear_solver)
    _, vjp = jax.vjp(lambda p: residual(model, u, p), params)
    (g_params,) = vjp(-a)
    return jax.tree_util.tree_map(_zero_cotangent, model), g_params, jnp.zeros_like(u)


_solve.defvjp(_solve_fwd, _solve_bwd)


@partial(jax.jit, static_argnames=("options",))
def _equilibrium_jit(model, params, u0, options):
    return _solve(model, params, jax.lax.stop_gradient(u0), options)


def equilibrium(model: Model, params: Params, u0: jax.Array | None = None,
                options: NewtonOptions = NewtonOptions()) -> EquilibriumResult:
    """Static equilibrium u* with r(u*; params) = 0, differentiable in params (implicitly).

    model: from `build_model`; params: `Params`; u0: (n_free,) initial guess [m] (default
    the undeformed state; a previous frame's state warm-starts). Returns an
    EquilibriumResult; when `converged` is False, `u` is the last converged load step's
    state (load_factor < 1), never an unconverged iterate.
    """
    # canonical float leaves: a Python float (weakly typed) and an array of the same value
    # must not compile twice
    dtype = jnp.result_type(float)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), params)
    u0 = jnp.zeros(model.static.n_free, dtype) if u0 is None else jnp.asarray(u0, dtype)
    return _equilibrium_jit(model, params, u0, options)


def solve_full(model: Model, params: Params, **kw):
    """Equilibrium plus the (n_nodes, 3) nodal displacement [m]."""
    res = equilibrium(model, params, **kw)
    return res, full_displacement(model, res.u)
