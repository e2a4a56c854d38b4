"""Newton equilibrium with line search and adaptive load stepping, and its implicit gradient.

`equilibrium(model, params)` is jit-compiled once per model (mesh): parameters and loads are
traced, so changing them never recompiles. The whole Newton loop runs inside one
`lax.while_loop`; each linear solve goes to the selected backend (`linsolve`).

Derivatives are implicit: at the converged state u*(theta), r(u*, theta) = 0, so
du* = -K^-1 dr/dtheta dtheta (forward mode, a custom JVP whose solve is a
`custom_linear_solve`) and, transposed, dL/dtheta = -a^T dr/dtheta with K a = dL/du* (reverse
mode: one adjoint solve with the tangent at the solution and one vector-Jacobian product of
the residual) -- never differentiation through the iterations. Second derivatives (the inverse
problem's exact optimality conditions) compose from the same rule.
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
    included) [-]; stall_rtol: also converged when ||r|| <= stall_rtol * ||f_ext|| and either
    a Newton step no longer halves it (round-off floor) or the last Newton correction was
    below step_rtol * ||u|| (quadratic convergence leaves an error of order step^2, under
    round-off: this saves the iteration that would only find the floor) [-]; max_iters: total Newton iterations over all load steps; max_step_iters:
    iterations before a load step is halved; free_steps: the first Newton steps of a load
    step are taken in full (halved only while the energy is not finite), later ones must
    decrease the energy (Armijo) -- and a load step whose energy after `free_steps` is above
    its start is halved (a watchdog; see `_newton`); line_search_steps: step halvings tried;
    initial_load_step: first load increment [-]; min_load_step: smallest load increment
    before giving up [-]; linear_solver: backend name.
    """

    rtol: float = 1e-8
    stall_rtol: float = 1e-6
    step_rtol: float = 1e-8
    max_iters: int = 200
    max_step_iters: int = 25
    free_steps: int = 5
    line_search_steps: int = 8
    initial_load_step: float = 1.0
    min_load_step: float = 1.0 / 64
    linear_solver: str = linsolve.DEFAULT_SOLVER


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
    """Newton on the full model: sparse tangent, factorised by `opts.linear_solver`."""
    def direction(u, p, r):
        return linsolve.solve(model.static, tangent_values(model, u, p), -r, method=opts.linear_solver)
    return newton_loop(lambda u, p: energy(model, u, p), lambda u, p: residual(model, u, p), direction,
                       params, u0, opts)


def newton_loop(energy_fn, residual_fn, direction_fn, params: Params, u0: jax.Array,
                opts: NewtonOptions) -> EquilibriumResult:
    """Newton iterations over adaptive load steps in one while_loop (see NewtonOptions), for
    any discretisation given as energy_fn(u, p) [J], residual_fn(u, p) (n,) [N] and
    direction_fn(u, p, r) = -K(u)^-1 r [m] (the full model; the reduced one of `reduced`).

    Globalisation. Slender bodies: the linearised first step stretches the body (the energy
    rises by orders of magnitude) although full Newton steps then converge quadratically; an
    energy-monotone line search there crawls (strip: 29 iterations instead of 8). So the first
    `free_steps` steps of a load step are taken in full while the Newton steps shrink
    (||du_k|| <= ||du_k-1||, a contraction test in the spirit of Deuflhard's affine-covariant
    Newton). A step that grows means the last full step went astray (finger: 22 mm, then
    156 mm): return to the point before it and line-search along its direction (Armijo on the
    energy), monotone for the rest of the load step. A watchdog halves the load increment when
    the energy after the free steps is still above the step's start, or after
    `max_step_iters`.
    """
    dtype = u0.dtype
    ref = jnp.linalg.norm(residual_fn(jnp.zeros_like(u0), params))
    tol = opts.rtol * ref

    def finite_energy(u, p):
        e = energy_fn(u, p)
        return jnp.where(jnp.isfinite(e), e, jnp.inf)

    def line_search(u, du, e0, slope, p, monotone):
        """Largest alpha in 1, 1/2, ... with finite energy and, if monotone, Armijo decrease."""
        slack = 1e-11 * jnp.abs(e0)  # energy round-off: do not reject steps that only fail by it

        def cond(c):
            alpha, e, k = c
            reject = (e > e0 + 1e-4 * alpha * slope + slack) & monotone
            return (reject | ~jnp.isfinite(e)) & (k < opts.line_search_steps)

        def body(c):
            alpha, _, k = c
            alpha = 0.5 * alpha
            return alpha, finite_energy(u + alpha * du, p), k + 1

        alpha, e, _ = jax.lax.while_loop(cond, body, (jnp.ones((), dtype), finite_energy(u + du, p), 0))
        ok = jnp.all(jnp.isfinite(du)) & jnp.isfinite(e)
        return jnp.where(ok, u + alpha * du, jnp.full_like(u, jnp.nan))

    def predict(u_acc, t_acc, u_prev, t_prev, t_next):
        """Secant predictor along the load path (zero slope on the first step)."""
        span = t_acc - t_prev
        slope = jnp.where(span > 0, (t_next - t_acc) / jnp.where(span > 0, span, 1.0), 0.0)
        return u_acc + slope * (u_acc - u_prev)

    RUNNING, CONVERGED, FAILED = 0, 1, 2
    inf = jnp.asarray(jnp.inf, dtype)

    def new_step(c, u, dt, status):
        """Carry for a fresh load step starting at u."""
        return dict(c, u=u, dt=dt, k=0, rn_prev=inf, e_start=inf, free=True, u_back=u,
                    du_back=jnp.zeros_like(u), e_back=inf, slope_back=jnp.zeros((), dtype), status=status)

    def body(c):
        t = jnp.minimum(c["t_acc"] + c["dt"], 1.0)
        p = scale_loads(params, t)
        u, k = c["u"], c["k"]
        r = residual_fn(u, p)
        rn = jnp.linalg.norm(r)
        # round-off floor: Newton no longer halves |r|, and |r| is small against the load or
        # the last step was at round-off level against u (tiny loads, where |f_ext| is itself
        # below the internal forces' round-off)
        last_step, un = jnp.linalg.norm(c["du_back"]), jnp.linalg.norm(u)
        below_stall = rn <= opts.stall_rtol * ref * t
        stalled = (k > 0) & (rn > 0.5 * c["rn_prev"]) & (below_stall | (last_step <= 1e-10 * un))
        settled = (k > 0) & (last_step <= opts.step_rtol * un) & below_stall
        ok = (rn <= tol * t) | stalled | settled
        bad = (~jnp.isfinite(rn)) | (k >= opts.max_step_iters)

        def accept(c):
            done = t >= 1.0
            ndt = jnp.where(done, c["dt"], jnp.minimum(2.0 * c["dt"], 1.0 - t))
            un = predict(u, t, c["u_acc"], c["t_acc"], jnp.minimum(t + ndt, 1.0))
            c = dict(c, u_acc=u, t_acc=t, u_prev=c["u_acc"], t_prev=c["t_acc"], rn_acc=rn)
            return new_step(c, un, ndt, jnp.where(done, CONVERGED, RUNNING))

        def cut(c):
            ndt = 0.5 * c["dt"]
            un = predict(c["u_acc"], c["t_acc"], c["u_prev"], c["t_prev"], c["t_acc"] + ndt)
            return new_step(c, un, ndt, jnp.where(ndt < opts.min_load_step, FAILED, RUNNING))

        def step(c):
            du = direction_fn(u, p, r)
            e = finite_energy(u, p)
            slope = jnp.dot(r, du)  # directional derivative of Pi along du (< 0 for descent)
            grew = c["free"] & (k > 0) & ~(jnp.linalg.norm(du) <= jnp.linalg.norm(c["du_back"]))
            free = c["free"] & (k < opts.free_steps) & ~grew
            pick = lambda back, here: jnp.where(grew, back, here)
            un = line_search(pick(c["u_back"], u), pick(c["du_back"], du), pick(c["e_back"], e),
                             pick(c["slope_back"], slope), p, monotone=~free)
            e_start = jnp.where(k == 0, e, c["e_start"])
            diverging = (k == opts.free_steps) & (e > e_start) & (c["dt"] > opts.min_load_step)
            return dict(c, u=un, k=jnp.where(diverging, opts.max_step_iters, k + 1), n=c["n"] + 1, rn_prev=rn,
                        e_start=e_start, free=free, u_back=u, du_back=du, e_back=e, slope_back=slope,
                        status=jnp.where(c["n"] + 1 >= opts.max_iters, FAILED, RUNNING))

        branch = jnp.where(ok, 0, jnp.where(bad, 1, 2))
        return jax.lax.switch(branch, (accept, cut, step), c)

    zero = jnp.zeros((), dtype)
    init = dict(u_acc=u0, t_acc=zero, u_prev=u0, t_prev=zero, n=0, rn_acc=inf)
    init = new_step(init, u0, jnp.asarray(opts.initial_load_step, dtype), RUNNING)
    # a zero load is solved by u = 0 exactly
    init = jax.lax.cond(ref == 0, lambda c: dict(c, u=jnp.zeros_like(u0), u_acc=jnp.zeros_like(u0),
                                                 t_acc=jnp.ones((), dtype), rn_acc=zero, status=CONVERGED),
                        lambda c: c, init)
    c = jax.lax.while_loop(lambda c: c["status"] == RUNNING, body, init)
    converged = c["status"] == CONVERGED
    # residual norm: of the returned state (the last accepted load step's when not converged)
    return EquilibriumResult(c["u_acc"], c["n"], c["rn_acc"], converged, c["t_acc"])


def tangent_solve(model: Model, u: jax.Array, params: Params, b: jax.Array,
                  linear_solver: str = linsolve.DEFAULT_SOLVER, K: jax.Array | None = None) -> jax.Array:
    """K(u)^-1 b [m] for b (n_free,) or (n_free, k) [N], as a `jax.lax.custom_linear_solve`:
    differentiable in u, params and b in forward and reverse mode (its transpose is the same
    solve, K being symmetric), with the sparse factorisation on the host. Under vmap all
    right-hand sides share one factorisation. K: the tangent's CSC data at u if assembled."""
    K = jax.lax.stop_gradient(tangent_values(model, u, params) if K is None else K)  # for the factorisation
    matvec = lambda v: jax.jvp(lambda w: residual(model, w, params), (u,), (v,))[1]  # exact K v
    solve = lambda _, rhs: linsolve.solve(model.static, K, rhs, method=linear_solver)
    if b.ndim == 2:
        return jax.vmap(lambda col: jax.lax.custom_linear_solve(matvec, col, solve, symmetric=True),
                        in_axes=1, out_axes=1)(b)
    return jax.lax.custom_linear_solve(matvec, b, solve, symmetric=True)


@partial(jax.custom_jvp, nondiff_argnums=(3,))
def newton_solve(model: Model, params: Params, u0: jax.Array, opts: NewtonOptions) -> EquilibriumResult:
    """The traceable equilibrium (use inside jit; `equilibrium` is the user entry point):
    Newton from u0 (not differentiated), implicit derivatives in params."""
    return _newton(model, params, u0, opts)


def _float0_like(x):
    return np.zeros(np.shape(x), dtype=jax.dtypes.float0)


@newton_solve.defjvp
def _solve_jvp(opts, primals, tangents):
    # implicit function theorem at r(u*, theta) = 0: du* = -K^-1 (dr/dtheta) dtheta. Reverse
    # mode transposes this: one adjoint solve with K at the solution, one VJP of r -- never
    # differentiation through the Newton iterations. Tangents of the model's arrays (mesh
    # geometry) are not propagated.
    model, params, u0 = primals
    _, dparams, _ = tangents
    res = newton_solve(model, params, u0, opts)
    dr = jax.jvp(lambda p: residual(model, res.u, p), (params,), (dparams,))[1]
    du = tangent_solve(model, res.u, params, -dr, opts.linear_solver)
    zero = jnp.zeros_like(res.residual_norm)
    return res, EquilibriumResult(du, _float0_like(res.iterations), zero, _float0_like(res.converged), zero)


@partial(jax.jit, static_argnames=("options",))
def _equilibrium_jit(model, params, u0, options):
    return newton_solve(model, params, jax.lax.stop_gradient(u0), options)


def equilibrium(model: Model, params: Params, u0: jax.Array | None = None,
                options: NewtonOptions = NewtonOptions()) -> EquilibriumResult:
    """Static equilibrium u* with r(u*; params) = 0, differentiable in params (implicitly).

    model: from `build_model`; params: `Params`; u0: (n_free,) initial guess [m] (default
    the undeformed state; a previous frame's state warm-starts). Returns an
    EquilibriumResult; when `converged` is False, `u` is the last converged load step's
    state (load_factor < 1), never an unconverged iterate.
    """
    params = canonical_params(params)
    dtype = params.E.dtype
    u0 = jnp.zeros(model.static.n_free, dtype) if u0 is None else jnp.asarray(u0, dtype)
    return _equilibrium_jit(model, params, u0, options)


def canonical_params(params: Params) -> Params:
    """Params with every leaf a float array of the default float dtype: a Python float
    (weakly typed) and an array of the same value must not compile a jitted entry twice."""
    dtype = jnp.result_type(float)
    same = lambda x: isinstance(x, jax.Array) and x.dtype == dtype and not x.weak_type
    # leaves already canonical are kept: a conversion is a dispatch (~20 us), per estimator frame
    return jax.tree_util.tree_map(lambda x: x if same(x) else jnp.asarray(x, dtype=dtype), params)


def solve_full(model: Model, params: Params, **kw):
    """Equilibrium plus the (n_nodes, 3) nodal displacement [m]."""
    res = equilibrium(model, params, **kw)
    return res, full_displacement(model, res.u)
