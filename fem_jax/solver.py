"""Newton equilibrium with line search and adaptive load stepping, and its implicit gradient.

`equilibrium(model, params)` is jit-compiled once per model (mesh): parameters and loads are
traced, so changing them never recompiles. The whole Newton loop runs inside one
`lax.while_loop` over a `NewtonState`; each linear solve goes to the selected backend
(`linsolve`). The result carries a `Status` code; `equilibrium` refuses non-physical
parameters and float32 up front (`validate_params`) rather than solve them.

Derivatives are implicit: at the converged state u*(theta), r(u*, theta) = 0, so
du* = -K^-1 dr/dtheta dtheta (forward mode, a custom JVP whose solve is a
`custom_linear_solve`) and, transposed, dL/dtheta = -a^T dr/dtheta with K a = dL/du* (reverse
mode: one adjoint solve with the tangent at the solution and one vector-Jacobian product of
the residual) -- never differentiation through the iterations. Second derivatives (the inverse
problem's exact optimality conditions) compose from the same rule.
"""
from __future__ import annotations

import enum
import math
from functools import partial
from typing import Callable, NamedTuple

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
    round-off: this saves the iteration that would only find the floor) [-].
    max_iters: cap on the Newton iterations of all load increments together (None: none
    beyond max_increments x max_step_iters); max_step_iters: the iteration budget of one load
    increment, after which it is cut back (halved); free_steps: the first Newton steps of an
    increment are taken in full (halved only while the energy is not finite), later ones
    must decrease the energy (Armijo); line_search_steps: step halvings tried;
    initial_load_step: first load increment [-]; min_load_step: smallest load increment
    before giving up [-]; linear_solver: backend name.
    max_increments: load increments tried (accepted and cut back) before giving up;
    progress_steps: an increment whose Newton decrement |r . du| [J] has not fallen 4x in
    this many iterations is cut back; first_damping: so is one whose full steps (or first
    two steps) must be shortened below this fraction of the Newton step [-] (the finger's
    first steps from rest inflate its roof and are damped to ~0.2 on their way to the membrane
    solution: that increment is fine, so the threshold sits below it);
    target_step_iters: an increment that converged in at most this many iterations doubles
    the next one, in more than twice as many it halves it (see `newton_loop`).
    """

    rtol: float = 1e-8
    stall_rtol: float = 1e-6
    step_rtol: float = 1e-8
    max_iters: int | None = None
    max_step_iters: int = 25
    free_steps: int = 5
    line_search_steps: int = 8
    initial_load_step: float = 1.0
    min_load_step: float = 1.0 / 64
    linear_solver: str = linsolve.DEFAULT_SOLVER
    max_increments: int = 40
    progress_steps: int = 4
    first_damping: float = 0.1
    target_step_iters: int = 10


class Status(enum.IntEnum):
    """Outcome of an equilibrium solve (EquilibriumResult.status): only CONVERGED is an
    equilibrium at the requested loads."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    MAX_INCREMENTS = 2
    MIN_LOAD_STEP = 3
    BAD_INPUT = 4

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]


_STATUS_MESSAGES = {
    Status.CONVERGED: "converged at the full load",
    Status.MAX_ITERATIONS: "max_iters Newton iterations spent before the full load was reached",
    Status.MAX_INCREMENTS: "max_increments load increments tried before the full load was reached",
    Status.MIN_LOAD_STEP: "a load increment failed at min_load_step",
    Status.BAD_INPUT: "non-finite loads, parameters or initial state",
}
# the bare codes, for comparisons inside jit; _RUNNING is the loop's own
CONVERGED, MAX_ITERATIONS, MAX_INCREMENTS, MIN_LOAD_STEP, BAD_INPUT = (int(s) for s in Status)
_RUNNING = -1


class EquilibriumResult(NamedTuple):
    """u (n_free,) [m]; iterations: Newton iterations (linear solves) in all; residual_norm:
    ||r(u; params)|| at the requested (full) load [N], also when not converged; converged
    (bool); load_factor: the load fraction u is in equilibrium with (1 when converged) [-];
    increments: load increments accepted; cutbacks: increments cut back (halved);
    max_increment_iters: most Newton iterations one accepted increment took; status: a
    `Status` code, why the solve stopped."""

    u: jax.Array
    iterations: jax.Array
    residual_norm: jax.Array
    converged: jax.Array
    load_factor: jax.Array
    increments: jax.Array = 0
    cutbacks: jax.Array = 0
    max_increment_iters: jax.Array = 0
    status: jax.Array = CONVERGED


def scale_loads(params: Params, t) -> Params:
    """Params with every load (pressure, pad forces, gravity) multiplied by t."""
    return params._replace(pressure=t * params.pressure, forces=t * params.forces, gravity=t * params.gravity)


def _newton(model: Model, params: Params, u0: jax.Array, opts: NewtonOptions) -> EquilibriumResult:
    """Newton on the full model: sparse tangent, factorised by `opts.linear_solver`."""
    def direction(u, p, r):
        return linsolve.solve(model.static, tangent_values(model, u, p), -r, method=opts.linear_solver)
    return newton_loop(lambda u, p: energy(model, u, p), lambda u, p: residual(model, u, p), direction,
                       params, u0, opts)


# ---------------------------------------------------------------- the Newton loop


class _Problem(NamedTuple):
    """What the loop's steps close over: energy(u, p) [J], residual(u, p) (n,) [N],
    direction(u, p, r) = -K^-1 r (n,) [m], the full-load params, the options, ||f_ext|| [N]."""

    energy: Callable
    residual: Callable
    direction: Callable
    params: Params
    opts: NewtonOptions
    ref: jax.Array


class _Iterate(NamedTuple):
    """A Newton iterate u (n,) [m], the Newton step du (n,) [m] taken from it, its energy e
    [J] and the energy's slope r . du along the step [J]."""

    u: jax.Array
    du: jax.Array
    e: jax.Array
    slope: jax.Array


class NewtonState(NamedTuple):
    """Carry of `newton_loop`: the load increment being solved, the last accepted
    equilibrium, and counters. Vectors (n,) [m], energies [J], residual norms [N], load
    factors [-]."""

    u: jax.Array           # current iterate of this increment
    dt: jax.Array          # this increment: it solves load factor min(t_acc + dt, 1)
    k: jax.Array           # Newton iterations in this increment
    free: jax.Array        # full Newton steps still allowed (contraction phase)
    give_up: jax.Array     # cut this increment back at the next pass
    e_start: jax.Array     # energy at the increment's first iterate
    rn_last: jax.Array     # ||r|| at the last iterate
    decrement: jax.Array   # Newton decrement |r . du| when it last fell 4x [J] ...
    k_decrement: jax.Array  # ... and the iteration it did
    last: _Iterate         # the last iterate and the step taken from it
    u_acc: jax.Array       # last accepted equilibrium, its load factor and ||r||
    t_acc: jax.Array
    rn_acc: jax.Array
    n: jax.Array           # Newton iterations in all
    increments: jax.Array  # accepted increments
    cutbacks: jax.Array    # increments cut back
    max_k: jax.Array       # most Newton iterations an accepted increment took
    status: jax.Array      # _RUNNING or a Status code


def _finite_energy(prob: _Problem, u, p):
    e = prob.energy(u, p)
    return jnp.where(jnp.isfinite(e), e, jnp.inf)


def _line_search(prob: _Problem, start: _Iterate, p, monotone):
    """(start.u + alpha start.du, alpha, found) for the largest alpha in 1, 1/2, ...
    (opts.line_search_steps halvings) with finite energy and, if monotone, Armijo decrease;
    found: there is one (else the last halving is returned; NaN where the step or its
    energy is not finite)."""
    u, du, e0, slope = start
    slack = 1e-11 * jnp.abs(e0)  # energy round-off: do not reject steps that only fail by it

    def rejected(alpha, e):
        return ((e > e0 + 1e-4 * alpha * slope + slack) & monotone) | ~jnp.isfinite(e)

    def cond(c):
        alpha, e, k = c
        return rejected(alpha, e) & (k < prob.opts.line_search_steps)

    def body(c):
        alpha, _, k = c
        alpha = 0.5 * alpha
        return alpha, _finite_energy(prob, u + alpha * du, p), k + 1

    alpha, e, _ = jax.lax.while_loop(cond, body, (jnp.ones((), u.dtype), _finite_energy(prob, u + du, p), 0))
    ok = jnp.all(jnp.isfinite(du)) & jnp.isfinite(e)
    return jnp.where(ok, u + alpha * du, jnp.full_like(u, jnp.nan)), alpha, ok & ~rejected(alpha, e)


def _start_increment(s: NewtonState, dt, status) -> NewtonState:
    """s with a fresh increment of size dt from the last accepted equilibrium."""
    inf = jnp.full((), jnp.inf, s.u.dtype)
    return s._replace(u=s.u_acc, dt=dt, k=0, free=True, give_up=False, e_start=inf, rn_last=inf,
                      decrement=inf, k_decrement=0,
                      last=_Iterate(s.u_acc, jnp.zeros_like(s.u_acc), inf, jnp.zeros((), s.u.dtype)), status=status)


def _init(prob: _Problem, u0) -> NewtonState:
    """The state before the first iteration: the first increment from u0, or done (a zero
    load is solved by u = 0 exactly; non-finite loads or u0 are BAD_INPUT)."""
    zero, inf = jnp.zeros((), u0.dtype), jnp.full((), jnp.inf, u0.dtype)
    s = NewtonState(u=u0, dt=zero, k=0, free=True, give_up=False, e_start=inf, rn_last=inf, decrement=inf,
                    k_decrement=0, last=_Iterate(u0, u0, inf, zero), u_acc=u0, t_acc=zero, rn_acc=inf, n=0,
                    increments=0, cutbacks=0, max_k=0, status=_RUNNING)
    s = _start_increment(s, jnp.asarray(prob.opts.initial_load_step, u0.dtype), _RUNNING)
    zero_load = s._replace(u=jnp.zeros_like(u0), u_acc=jnp.zeros_like(u0), t_acc=jnp.ones((), u0.dtype),
                           rn_acc=zero, status=CONVERGED)
    bad = ~jnp.isfinite(prob.ref) | ~jnp.all(jnp.isfinite(u0))
    return jax.lax.cond(bad, lambda: s._replace(status=BAD_INPUT),
                        lambda: jax.lax.cond(prob.ref == 0, lambda: zero_load, lambda: s))


def _converged_at(prob: _Problem, s: NewtonState, t, rn):
    """Whether the iterate s.u, with ||r|| = rn [N], is the equilibrium at load factor t."""
    opts = prob.opts
    last_step, un = jnp.linalg.norm(s.last.du), jnp.linalg.norm(s.u)
    # round-off floor: Newton no longer halves |r|, and |r| is small against the load or the
    # last step was at round-off level against u (tiny loads, where |f_ext| is itself below
    # the internal forces' round-off)
    below_stall = rn <= opts.stall_rtol * prob.ref * t
    stalled = (s.k > 0) & (rn > 0.5 * s.rn_last) & (below_stall | (last_step <= 1e-10 * un))
    settled = (s.k > 0) & (last_step <= opts.step_rtol * un) & below_stall
    return (rn <= opts.rtol * prob.ref * t) | stalled | settled


def _budget(prob: _Problem, s: NewtonState):
    """MAX_INCREMENTS or MAX_ITERATIONS where s has spent that budget, else _RUNNING."""
    opts = prob.opts
    status = jnp.where(s.increments + s.cutbacks >= opts.max_increments, MAX_INCREMENTS, _RUNNING)
    if opts.max_iters is not None:
        status = jnp.where(s.n >= opts.max_iters, MAX_ITERATIONS, status)
    return status


def _accept(prob: _Problem, s: NewtonState, t, rn) -> NewtonState:
    """Take s.u as the equilibrium at load factor t, and size the next increment by how
    hard this one was."""
    opts = prob.opts
    done = t >= 1.0
    grow = jnp.where(s.k <= opts.target_step_iters, 2.0, jnp.where(s.k > 2 * opts.target_step_iters, 0.5, 1.0))
    dt = jnp.minimum(jnp.maximum(grow * s.dt, opts.min_load_step), 1.0 - t)
    s = s._replace(u_acc=s.u, t_acc=t, rn_acc=rn, increments=s.increments + 1, max_k=jnp.maximum(s.max_k, s.k))
    return _start_increment(s, jnp.where(done, s.dt, dt), jnp.where(done, CONVERGED, _budget(prob, s)))


def _cut_back(prob: _Problem, s: NewtonState) -> NewtonState:
    """Abandon this increment: half of it again from the last accepted equilibrium."""
    dt = 0.5 * s.dt
    s = s._replace(cutbacks=s.cutbacks + 1)
    return _start_increment(s, dt, jnp.where(dt < prob.opts.min_load_step, MIN_LOAD_STEP, _budget(prob, s)))


def _newton_step(prob: _Problem, s: NewtonState, t, p, r, rn) -> NewtonState:
    """One Newton iteration at load factor t (loads p) from s.u, whose residual is r (n,)
    [N], ||r|| = rn.

    Contraction phase (s.free): the step is taken in full (halved only while the energy is
    not finite) while Newton steps shrink. A step longer than the last ends it; if the last
    step did not lower the energy either, it went astray: return to the iterate before it and
    line-search along its step. After that, or after opts.free_steps, every step must
    decrease the energy (Armijo)."""
    opts = prob.opts
    du = prob.direction(s.u, p, r)
    here = _Iterate(s.u, du, _finite_energy(prob, s.u, p), jnp.dot(r, du))  # slope < 0: descent
    grew = s.free & (s.k > 0) & ~(jnp.linalg.norm(du) <= jnp.linalg.norm(s.last.du))
    free = s.free & (s.k < opts.free_steps) & ~grew
    astray = grew & ~(here.e < s.last.e)
    start = jax.tree_util.tree_map(lambda back, now: jnp.where(astray, back, now), s.last, here)
    u_next, alpha, found = _line_search(prob, start, p, monotone=~free)
    s = _watch(prob, s, t, rn, here, free, alpha, found)
    s = s._replace(u=u_next, k=s.k + 1, n=s.n + 1, free=free, rn_last=rn, last=here)
    if opts.max_iters is not None:
        s = s._replace(status=jnp.where(s.n >= opts.max_iters, MAX_ITERATIONS, s.status))
    return s


def _watch(prob: _Problem, s: NewtonState, t, rn, here: _Iterate, free, alpha, found) -> NewtonState:
    """s with give_up set (where a cut back is still allowed) when the increment looks too
    large for Newton after the step from `here` (line search: step length alpha, found an
    energy decrease): the energy after the free steps is above the increment's start (a
    watchdog), a free or first step needs a step length below opts.first_damping, a monotone
    line search finds no decrease, or the Newton decrement |r . du| [J] has not fallen 4x in
    opts.progress_steps iterations (a crawl)."""
    opts = prob.opts
    e_start = jnp.where(s.k == 0, here.e, s.e_start)
    decrement = jnp.abs(here.slope)
    fell = free | (decrement <= 0.25 * s.decrement)
    k_decrement = jnp.where(fell, s.k, s.k_decrement)
    diverging = (s.k == opts.free_steps) & (here.e > e_start)
    too_damped = (free | (s.k <= 1)) & (alpha < opts.first_damping)
    no_descent = ~free & ~found & (rn > opts.stall_rtol * prob.ref * t)  # not at the round-off floor
    crawling = s.k - k_decrement >= opts.progress_steps
    can_cut = 0.5 * s.dt >= opts.min_load_step
    return s._replace(give_up=(diverging | too_damped | no_descent | crawling) & can_cut, e_start=e_start,
                      decrement=jnp.where(fell, decrement, s.decrement), k_decrement=k_decrement)


def _iteration(prob: _Problem, s: NewtonState) -> NewtonState:
    """One pass of the loop at load factor t = min(t_acc + dt, 1): accept the iterate, cut
    the increment back, or take a Newton step."""
    t = jnp.minimum(s.t_acc + s.dt, 1.0)
    p = scale_loads(prob.params, t)
    r = prob.residual(s.u, p)
    rn = jnp.linalg.norm(r)
    bad = ~jnp.isfinite(rn) | (s.k >= prob.opts.max_step_iters) | s.give_up
    branch = jnp.where(_converged_at(prob, s, t, rn), 0, jnp.where(bad, 1, 2))
    return jax.lax.switch(branch, (lambda s: _accept(prob, s, t, rn), lambda s: _cut_back(prob, s),
                                   lambda s: _newton_step(prob, s, t, p, r, rn)), s)


def newton_loop(energy_fn, residual_fn, direction_fn, params: Params, u0: jax.Array,
                opts: NewtonOptions) -> EquilibriumResult:
    """Newton iterations over adaptive load increments in one while_loop, for any
    discretisation given as energy_fn(u, p) [J], residual_fn(u, p) (n,) [N] and
    direction_fn(u, p, r) = -K(u)^-1 r (n,) [m] (the full model; the reduced one of
    `reduced`); u0 (n,) [m] the first iterate. Options: `NewtonOptions`.

    Globalisation. Slender bodies: the linearised first step stretches the body (the energy
    rises by orders of magnitude) although full Newton steps then converge quadratically, so
    the first steps of an increment are taken in full while they contract (||du_k|| <=
    ||du_k-1||, a test in the spirit of Deuflhard's affine-covariant Newton), energy-monotone
    line search after that (`_newton_step`).

    Load stepping. The first increment is opts.initial_load_step (the full load by default).
    Each increment has its own iteration budget (opts.max_step_iters); one that Newton cannot
    solve is detected early (`_watch`) and cut back to half from the last accepted equilibrium.
    An accepted increment sizes the next: doubled when it took at most
    opts.target_step_iters iterations, halved when it took more than twice as many. Each
    increment starts from the last equilibrium (its first Newton step is the tangent
    predictor: a linear extrapolation of displacements stretches a rotating body).
    """
    ref = jnp.linalg.norm(residual_fn(jnp.zeros_like(u0), params))
    prob = _Problem(energy_fn, residual_fn, direction_fn, params, opts, ref)
    s = jax.lax.while_loop(lambda s: s.status == _RUNNING, lambda s: _iteration(prob, s), _init(prob, u0))
    converged = s.status == CONVERGED
    # judged at the requested load, not at the load factor it is in equilibrium with
    rn = jax.lax.cond(converged, lambda: s.rn_acc, lambda: jnp.linalg.norm(residual_fn(s.u_acc, params)))
    return EquilibriumResult(s.u_acc, s.n, rn, converged, s.t_acc, s.increments, s.cutbacks, s.max_k, s.status)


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
    counts = [_float0_like(c) for c in (res.iterations, res.increments, res.cutbacks, res.max_increment_iters, res.status)]
    return res, EquilibriumResult(du, counts[0], zero, _float0_like(res.converged), zero, *counts[1:])


@partial(jax.jit, static_argnames=("options",))
def _equilibrium_jit(model, params, u0, options):
    return newton_solve(model, params, jax.lax.stop_gradient(u0), options)


def equilibrium(model: Model, params: Params, u0: jax.Array | None = None,
                options: NewtonOptions = NewtonOptions()) -> EquilibriumResult:
    """Static equilibrium u* with r(u*; params) = 0, differentiable in params (implicitly).

    model: from `build_model`; params: `Params` (checked by `validate_params`: ValueError for
    non-physical values, non-finite loads or float64 disabled); u0: (n_free,) initial guess
    [m] (default the undeformed state; a previous frame's state warm-starts). Returns an
    EquilibriumResult; when `converged` is False, `u` is the last accepted load increment's
    state (load_factor < 1), never an unconverged iterate, its residual_norm is taken at the
    full load and `status` says why.
    """
    params = canonical_params(params)
    validate_params(params)
    dtype = params.E.dtype
    n = model.static.n_free
    if u0 is None:
        u0 = jnp.zeros(n, dtype)
    else:
        if np.shape(u0) != (n,):
            raise ValueError(f"u0 must have shape ({n},) (the model's free dofs), got {np.shape(u0)}")
        u0 = jnp.asarray(u0, dtype)
        if not isinstance(u0, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(u0))):
            raise ValueError("u0 contains NaN or infinite displacements")
    return _equilibrium_jit(model, params, u0, options)


# (field, unit, physical range or None for "finite", what it is); the ranges keep the
# energy convex at rest: mu = E / (2 (1 + nu)) > 0 and lam = E nu / ((1 + nu)(1 - 2 nu)) finite
_PARAM_RULES = (
    ("E", "Pa", lambda v: v > 0, "Young's modulus must be positive and finite"),
    ("nu", "", lambda v: (v > -1.0) & (v < 0.5),
     "Poisson ratio must lie in (-1, 0.5): 0.5 is incompressible (infinite bulk modulus), -1 has no shear stiffness"),
    ("scale", "", lambda v: v > 0, "the force/stiffness scale factor must be positive and finite"),
    ("pressure", "Pa", None, "chamber pressure must be finite"),
    ("forces", "N", None, "pad forces must be finite"),
    ("gravity", "m/s^2", None, "gravitational acceleration must be finite"),
    ("density", "kg/m^3", lambda v: v >= 0, "mass density must be non-negative and finite"),
)


def validate_params(params: Params) -> None:
    """ValueError naming the field, its value and unit unless params can be solved: E > 0
    [Pa], -1 < nu < 0.5, scale > 0, density >= 0 [kg/m^3], every load finite (pressure [Pa],
    forces [N], gravity [m/s^2]), and float64 enabled (`jax_enable_x64`; in float32 the
    Newton tolerances are below round-off). Host scalar checks on concrete values (use
    outside jit, on the params a solve will get); traced params pass unchecked."""
    leaves = jax.tree_util.tree_leaves(params)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    if not jax.config.jax_enable_x64:
        raise ValueError("float64 is disabled (jax_enable_x64 is False): the solver's tolerances and implicit "
                         "gradients need float64; call jax.config.update('jax_enable_x64', True) at start-up")
    # fast path, a few microseconds a frame: Python floats of the scalars, every load finite
    E, nu, scale, pressure, density = (np.asarray(x, float).item() for x in
                                       (params.E, params.nu, params.scale, params.pressure, params.density))
    loads = [pressure, *np.ravel(np.asarray(params.forces, float)).tolist(),
             *np.ravel(np.asarray(params.gravity, float)).tolist()]
    if (0 < E < math.inf and -1 < nu < 0.5 and 0 < scale < math.inf and 0 <= density < math.inf
            and all(map(math.isfinite, loads))):
        return
    for name, unit, in_range, what in _PARAM_RULES:
        v = np.asarray(getattr(params, name), dtype=float)
        bad = ~np.isfinite(v)
        if in_range is not None:
            bad |= ~in_range(v)
        if np.any(bad):
            i = np.flatnonzero(bad)[0]
            label = name if v.ndim == 0 else f"{name}[{i}]"
            raise ValueError(f"{label} = {v.reshape(-1)[i]:g}{' ' + unit if unit else ''}: {what}")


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
