"""A reduced-order model of the same FEM for the per-frame estimator: Galerkin projection on
a POD basis with ECSW hyper-reduction.

The free displacement is u = V q with V (n_free, r) orthonormal, and the reduced total
potential energy keeps the full model's terms, each evaluated on the few pieces that ECSW
chose, with non-negative weights:

    Pi_r(q) = s [ sum_{g in G} xi_g w_g psi(I + B_g q)  -  p (v(q) - v(0)) ]
            + sum_b bar_b(V_b q)  -  f . (P q)  -  rho g . (G q)

B_g = dF/dq at a kept quadrature point (constant), xi_g >= 0 its ECSW weight; v(q) the
chamber volume, which is a cubic polynomial of the nodal positions and so of q: its
coefficient tensors (r, r^2, r^3) are computed once and the pressure term is exact; V_b the
basis rows at a constraint-layer segment's nodes (few: kept exactly); P, G the projected unit
pad loads and nodal volumes. The residual is dPi_r/dq (r,), the tangent (r, r) is
sum_g xi_g w_g B_g^T C(F_g) B_g plus the exact volume and segment Hessians, so a Newton step is
a dense r x r solve and no step touches the full mesh. Energy, residual and tangent are the
projections of the full model's exactly when every quadrature point has weight 1 (tested).

Training (`build_reduced`): full-order equilibria at sampled actuation values (uniform in the
inverse problem's box, or a fraction of it) and their sensitivities du/dlam are the
snapshots; POD keeps the modes needed for a relative projection error below `pod_tol`;
ECSW (energy-conserving sampling and weighting, Farhat et al. 2014) fits the reduced internal
forces of the projected snapshots by a greedy non-negative least-squares selection of
quadrature points to `ecsw_tol`.

The reduced model only represents shapes near the span of its training: its error against the
full model is measured (`experiments.bench_estimate`), not assumed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import zipfile
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import nnls

from . import estimator as est
from . import inverse as inv
from . import solver as fsolver
from .materials import energy_density, first_piola, material_tangent
from .model import (Model, Params, bar_energy, body_laws, chamber_volume, dof_indices, effector_positions,
                    embedded_positions, full_displacement)


@dataclass(frozen=True, eq=False)
class ReducedStatic:
    """Host-side facts of a reduced model (hashed by identity): training summary."""

    n_modes: int
    n_points: int            # quadrature points ECSW kept (of the full model's n_el x n_q)
    pod_error: float         # relative projection error of the snapshots [-]
    ecsw_error: float        # relative reduced-force fit error on the training states [-]
    n_snapshots: int
    info: dict = field(default_factory=dict)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ReducedModel:
    """Arrays of the reduced energy (see the module docstring); `full` is the full model the
    basis lives in (its readouts and markers are used unchanged)."""

    full: Model
    V: jax.Array            # (n_free, r) orthonormal basis
    gp_B: jax.Array         # (g, 3, 3, r) dF/dq at the kept quadrature points [1/m]
    gp_w: jax.Array         # (g,) ECSW weight x quadrature weight [m^3]
    vol_1: jax.Array        # (r,) chamber volume v(q) = v(0) + vol_1 q + vol_2[q, q] + vol_3[q, q, q] [m^3]
    vol_2: jax.Array        # (r, r) (symmetric)
    vol_3: jax.Array        # (r, r, r) (symmetric)
    bar_x0: jax.Array       # (n_bars, 2, 3)
    bar_V: jax.Array        # (n_bars, 6, r)
    pad_r: jax.Array        # (n_pads, r) projected unit pad loads [N]
    grav_r: jax.Array       # (3, r) projected nodal volumes per axis [m^3]
    eff_V: dict             # point-set name -> (k, n_en, 3, r) basis at each point's element
    snap_q: jax.Array       # (k, r) reduced equilibria: `fem_jax.batch`'s predictors (`with_predictors`)
    snap_lam: jax.Array     # (k, n_act) their actuation [Pa, N] in the training spec's order
    snap_dq: jax.Array      # (k, r, n_act) their sensitivities dq/dlam [1/Pa, 1/N]
    snap_material: jax.Array  # (2,) (E [Pa], scale [-]) they were computed at
    inert: jax.Array        # (r,) stiffness [N/m] holding padding modes at 0 (`common_shape`); 0 on trained modes
    static: ReducedStatic = field(metadata=dict(static=True))

    def estimate_frame(self, spec: est.InverseSpec, params: Params, target, known_values, u0, lam0) -> est.EstimateResult:
        """One frame of `inverse.estimate` on this discretisation (`estimate_reduced_jit`)."""
        return estimate_reduced_jit(self, spec, params, target, known_values, u0, lam0)


def _full_basis(model: Model, V: np.ndarray) -> np.ndarray:
    """(3 n_nodes, r): V on the free dofs, zero on the held ones."""
    B = np.zeros((3 * model.nodes.shape[0], V.shape[1]))
    B[np.asarray(model.free)] = V
    return B


def gauss_point_operators(model: Model, B: np.ndarray) -> np.ndarray:
    """dF/dq (n_el n_q, 3, 3, r) at every quadrature point (element-major) for the full-dof
    basis B (3 n_nodes, r): dF_ij/dq = sum_a B[(a, i), :] dN_a/dX_j -- constant, so that
    F = I + B_g q needs no element gathers."""
    cells = np.asarray(model.cells)
    el_V = B[dof_indices(cells)].reshape(len(cells), -1, 3, B.shape[1])  # (n_el, n_en, 3, r)
    return np.einsum("eair,eqaj->eqijr", el_V, np.asarray(model.dNdX)).reshape(-1, 3, 3, B.shape[1])


def _volume_tensors(model: Model, V: np.ndarray):
    """Taylor coefficients at q = 0 of the chamber volume v(V q), a cubic: exact."""
    r = V.shape[1]
    if not model.chamber.shape[0]:
        return np.zeros(r), np.zeros((r, r)), np.zeros((r, r, r))
    Vj = jnp.asarray(V)
    v = lambda q: chamber_volume(model, full_displacement(model, Vj @ q))
    z = jnp.zeros(r)
    return (np.asarray(jax.grad(v)(z)), 0.5 * np.asarray(jax.hessian(v)(z)),
            np.asarray(jax.jacfwd(jax.hessian(v))(z)) / 6.0)


def assemble_reduced(model: Model, V, points, point_w, static: ReducedStatic) -> ReducedModel:
    """The ReducedModel of basis V (n_free, r) keeping quadrature points `points` (indices into
    the element-major n_el x n_q points) at ECSW weights point_w (weight 1 everywhere
    reproduces the full model's projection exactly). It keeps no predictors for the batched
    estimator (`with_predictors` adds them)."""
    V = np.asarray(V, float)
    r = V.shape[1]
    B = _full_basis(model, V)
    cells, bars = np.asarray(model.cells), np.asarray(model.bars)
    nodes = np.asarray(model.nodes)
    points = np.asarray(points, int)
    pad_load = np.einsum("kn,ki->kni", np.asarray(model.pad_weights), np.asarray(model.pad_dirs)).reshape(
        len(model.static.pad_names), -1)
    vol = np.asarray(model.nodal_volume)
    grav = np.stack([np.kron(vol, np.eye(3)[i]) for i in range(3)])
    vol_1, vol_2, vol_3 = _volume_tensors(model, V)
    gp_B = gauss_point_operators(model, B)[points]
    gp_w = np.asarray(point_w, float) * np.asarray(model.qweights).reshape(-1)[points]
    return ReducedModel(
        full=model, V=jnp.asarray(V), gp_B=jnp.asarray(gp_B), gp_w=jnp.asarray(gp_w),
        vol_1=jnp.asarray(vol_1), vol_2=jnp.asarray(vol_2), vol_3=jnp.asarray(vol_3),
        bar_x0=jnp.asarray(nodes[bars] if len(bars) else np.zeros((0, 2, 3))),
        bar_V=jnp.asarray(B[dof_indices(bars)] if len(bars) else np.zeros((0, 6, r))),
        pad_r=jnp.asarray(pad_load @ B), grav_r=jnp.asarray(grav @ B),
        eff_V={name: jnp.asarray(B[dof_indices(cells[np.asarray(e)])].reshape(len(e), -1, 3, r))
               for name, (e, _, _) in model.effectors.items()},
        snap_q=jnp.zeros((0, r)), snap_lam=jnp.zeros((0, 0)), snap_dq=jnp.zeros((0, r, 0)),
        snap_material=jnp.ones(2), inert=jnp.zeros(r), static=static)


# ---------------------------------------------------------------- energy, residual, tangent


def _local(Vloc, q, shape):
    return jnp.einsum("kir,r->ki", Vloc, q).reshape((Vloc.shape[0],) + shape)


def _gp_F(gp_B, q):
    """Deformation gradients (g, 3, 3) F = I + B_g q at quadrature points with operators gp_B."""
    g, r = gp_B.shape[0], q.shape[0]
    return jnp.eye(3) + (gp_B.reshape(-1, r) @ q).reshape(g, 3, 3)  # 2-D product: XLA's batched one is slow


def load_energy(rm: ReducedModel, q: jax.Array, params: Params) -> jax.Array:
    """Pi_r without the body's strain energy: chamber pressure, constraint layer, dead loads [J]
    (the terms the actuators enter)."""
    e = -params.forces @ (rm.pad_r @ q) - params.density * params.gravity @ (rm.grav_r @ q)
    dv = rm.vol_1 @ q + q @ rm.vol_2 @ q + jnp.einsum("ijk,i,j,k->", rm.vol_3, q, q, q)
    e = e - params.scale * params.pressure * dv
    if rm.bar_x0.shape[0]:
        e = e + jnp.sum(jax.vmap(bar_energy)(rm.bar_x0 + _local(rm.bar_V, q, (2, 3)), rm.full.bar_l0, rm.full.bar_EA))
    return e


def reduced_energy(rm: ReducedModel, q: jax.Array, params: Params) -> jax.Array:
    """Pi_r(q) [J] of the reduced coordinates q (r,)."""
    F = _gp_F(rm.gp_B, q)
    psi = sum(c * jax.vmap(energy_density, in_axes=(None, 0, None, None))(law, F, params.E, params.nu)
              for law, c in body_laws(rm.full.static.material, params))
    return params.scale * jnp.dot(rm.gp_w, psi) + load_energy(rm, q, params) + 0.5 * jnp.dot(rm.inert, q * q)


def reduced_residual(rm: ReducedModel, q: jax.Array, params: Params) -> jax.Array:
    """dPi_r/dq (r,): s sum_g w_g B_g^T P(F_g) (closed-form stress) plus the other terms'
    gradient."""
    F = _gp_F(rm.gp_B, q)
    P = sum(c * jax.vmap(first_piola, in_axes=(None, 0, None, None))(law, F, params.E, params.nu)
            for law, c in body_laws(rm.full.static.material, params))
    # a row vector times B, not B^T times a column: XLA's CPU gemv on a transposed argument cost
    # ~5x (the batched estimator's residuals: 31 against 7 us on the strip)
    body = (rm.gp_w[:, None, None] * P).reshape(-1) @ rm.gp_B.reshape(-1, q.shape[0])
    return params.scale * body + jax.grad(load_energy, argnums=1)(rm, q, params) + rm.inert * q


def _project(Vloc, H):
    """sum_k Vloc_k^T H_k Vloc_k (r, r) of local Hessians H (k, n, n)."""
    return jnp.einsum("kir,kij,kjs->rs", Vloc, H, Vloc)


def reduced_tangent(rm: ReducedModel, q: jax.Array, params: Params) -> jax.Array:
    """d^2 Pi_r / dq^2 (r, r): sum_g w_g B_g^T C(F_g) B_g with the material tangent C = dP/dF
    (9 x 9, `materials.material_tangent`) -- one matrix product over all
    kept quadrature points -- plus the exact chamber-volume and segment Hessians."""
    r = q.shape[0]
    F = _gp_F(rm.gp_B, q)
    C = sum(c * material_tangent(law, F, params.E, params.nu)
            for law, c in body_laws(rm.full.static.material, params)).reshape(-1, 9, 9)
    B = rm.gp_B.reshape(-1, 9, r)
    CB = sum(C[:, :, j, None] * B[:, None, j, :] for j in range(9)).reshape(-1, r)  # unrolled: 2x XLA's batched dot
    K = params.scale * ((rm.gp_w[:, None, None] * B).reshape(-1, r).T @ CB)
    K = K - params.scale * params.pressure * (2.0 * rm.vol_2 + 6.0 * rm.vol_3 @ q)  # exact volume Hessian
    if rm.bar_x0.shape[0]:
        x = (rm.bar_x0 + _local(rm.bar_V, q, (2, 3))).reshape(-1, 6)
        Hb = jax.vmap(jax.hessian(lambda xb, l0, ea: bar_energy(xb.reshape(2, 3), l0, ea)))(x, rm.full.bar_l0, rm.full.bar_EA)
        K = K + _project(rm.bar_V, Hb)
    return K + jnp.diag(rm.inert)


def reduced_newton(rm: ReducedModel, params: Params, q0: jax.Array,
                   opts: fsolver.NewtonOptions = fsolver.NewtonOptions()) -> fsolver.EquilibriumResult:
    """Equilibrium of the reduced model (traceable): the full model's Newton loop (load
    stepping, line search) with dense r x r steps. Not differentiated implicitly."""
    direction = lambda q, p, r: -jnp.linalg.solve(reduced_tangent(rm, q, p), r)
    return fsolver.newton_loop(lambda q, p: reduced_energy(rm, q, p), lambda q, p: reduced_residual(rm, q, p),
                               direction, params, q0, opts)


@jax.jit
def reduced_equilibrium(rm: ReducedModel, params: Params, q0: jax.Array | None = None) -> fsolver.EquilibriumResult:
    """Reduced equilibrium from q0 (default rest); result.u is q (r,)."""
    q0 = jnp.zeros(rm.V.shape[1]) if q0 is None else q0
    return reduced_newton(rm, params, q0)


def common_shape(rms, params: Params) -> list:
    """The reduced models rms (of one full mesh, with as many predictors each) padded to one
    shape -- the most modes and kept quadrature points among them -- and one static, so that
    each jitted function compiles once for all of them (the finger's four per-contact-point
    models have 8-10 modes and 48-81 points: four compilations of every batched function, most
    of a diagnosis' first evaluation). Exact: padded quadrature points weigh 0; padded modes
    have zero basis vectors, so no load, readout or strain reaches them, and an inert stiffness
    (the trained modes' mean stiffness at rest, at params: for conditioning) holds them at 0.
    Models that differ in anything else are returned as they are."""
    r = max(rm.V.shape[1] for rm in rms)
    g = max(rm.gp_w.shape[0] for rm in rms)
    if len({(rm.snap_q.shape[0], rm.snap_lam.shape, id(rm.full.static)) for rm in rms}) > 1:
        return list(rms)
    static = ReducedStatic(n_modes=r, n_points=g, pod_error=max(rm.static.pod_error for rm in rms),
                           ecsw_error=max(rm.static.ecsw_error for rm in rms),
                           n_snapshots=max(rm.static.n_snapshots for rm in rms),
                           info=dict(padded_from=[[rm.V.shape[1], rm.gp_w.shape[0]] for rm in rms]))

    def pad(a, axes_to):  # zeros appended along the given {axis: new length}
        widths = [(0, axes_to.get(i, n) - n) for i, n in enumerate(a.shape)]
        return jnp.pad(a, widths)

    out = []
    for rm in rms:
        k = rm.V.shape[1]
        stiff = float(jnp.mean(jnp.diag(reduced_tangent(rm, jnp.zeros(k), params))))
        out.append(dataclasses.replace(
            rm, V=pad(rm.V, {1: r}), gp_B=pad(rm.gp_B, {0: g, 3: r}), gp_w=pad(rm.gp_w, {0: g}),
            vol_1=pad(rm.vol_1, {0: r}), vol_2=pad(rm.vol_2, {0: r, 1: r}), vol_3=pad(rm.vol_3, {0: r, 1: r, 2: r}),
            bar_V=pad(rm.bar_V, {2: r}), pad_r=pad(rm.pad_r, {1: r}), grav_r=pad(rm.grav_r, {1: r}),
            eff_V={n: pad(v, {3: r}) for n, v in rm.eff_V.items()}, snap_q=pad(rm.snap_q, {1: r}),
            snap_dq=pad(rm.snap_dq, {1: r}), inert=jnp.zeros(r).at[k:].set(stiff), static=static))
    return out


# ---------------------------------------------------------------- training


def ecsw_select(G: np.ndarray, tol: float, max_pieces: int | None = None):
    """Greedy non-negative least squares (ECSW): few columns of G (rows, n) and weights xi >= 0
    with ||G[:, sel] xi - b|| <= tol ||b||, b = G 1 (every piece at weight 1 is exact).
    Returns (sel (k,), xi (k,), relative error).

    Two economies keep it fast when G has thousands of rows (many snapshots x modes): the NNLS
    fits run on G's rows compressed onto its leading left singular vectors (the discarded part
    below tol / 100 of ||b||), while the stopping test and the returned error use G itself; and
    each greedy pass adds the best-scoring tenth of the current selection at once (at least
    one), so the passes grow geometrically (the finger's four contact points took over 7 min of
    NNLS one piece a pass)."""
    b = G.sum(axis=1)
    nb = np.linalg.norm(b)
    U, sv, _ = np.linalg.svd(G, full_matrices=False)
    tail = np.sqrt(np.maximum(np.sum(sv ** 2) - np.cumsum(sv ** 2), 0.0))
    k = int(np.argmax(tail <= 1e-2 * tol * nb)) + 1 if np.any(tail <= 1e-2 * tol * nb) else len(sv)
    Gc, bc = U[:, :k].T @ G, U[:, :k].T @ b
    sel, xi, res = np.zeros(0, int), np.zeros(0), b.copy()
    cap = max_pieces or G.shape[1]
    for _ in range(2 * G.shape[1]):
        if np.linalg.norm(res) <= tol * nb or len(sel) >= cap:
            break
        score = G.T @ res
        score[sel] = -np.inf
        add = np.argsort(score)[::-1][:max(1, min(len(sel) // 10, cap - len(sel)))]
        add = add[score[add] > 0]
        if not len(add):
            break
        cand = np.append(sel, add)
        w, _ = nnls(Gc[:, cand], bc, maxiter=50 * len(cand))
        keep = w > 0
        sel, xi = cand[keep], w[keep]
        res = b - G[:, sel] @ xi
    return sel, xi, float(np.linalg.norm(res) / nb)


def sample_actuation(spec: est.InverseSpec, n: int, fraction: float = 1.0, seed: int = 0) -> np.ndarray:
    """(n, n_act) actuation values uniform in the spec's box with every bound scaled by
    `fraction` about zero load (a box that excludes zero keeps its side)."""
    rng = np.random.default_rng(seed)
    lo, hi = fraction * np.asarray(spec.lower), fraction * np.asarray(spec.upper)
    return lo + (hi - lo) * rng.random((n, spec.n))


def _snapshots(model: Model, spec: est.InverseSpec, params: Params, samples: np.ndarray, progress: bool):
    """Full-order equilibria (k, n_free), sensitivities du/dlam (k, n_free, n_act) and the
    samples (k, n_act) they solved (each warm-started from the nearest solved one)."""
    from tqdm import tqdm
    U, X, solved = [], [], []
    response = jax.jit(lambda p, u: inv.effector_response(model, spec, p, u)[2])
    for lam in tqdm(samples, desc="reduced model: snapshots", unit="solve", disable=not progress, file=sys.stderr):
        p = est.with_actuation(model, spec, params, jnp.asarray(lam))
        u0 = U[int(np.argmin([np.linalg.norm(lam - s) for s in solved]))] if solved else None
        res = fsolver.equilibrium(model, p, u0=u0)
        if not bool(res.converged) and u0 is not None:
            res = fsolver.equilibrium(model, p)
        if not bool(res.converged):
            continue  # outside what the full model solves: not a shape to learn
        U.append(np.asarray(res.u))
        X.append(np.asarray(response(p, res.u)))
        solved.append(lam)
    if len(U) < 2:
        raise RuntimeError(f"reduced model: only {len(U)} of {len(samples)} training samples converged")
    return np.array(U), np.array(X), np.array(solved)


def _point_forces(model: Model, params: Params, B: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Reduced internal-force contributions (k, r, n_el n_q) of every quadrature point at the
    reduced states Q (k, r) -- the columns ECSW weights."""
    Bg = jnp.asarray(gauss_point_operators(model, B))
    wq = model.qweights.reshape(-1)

    @jax.jit
    def one(q):
        P = jax.vmap(first_piola, in_axes=(None, 0, None, None))(model.static.material, _gp_F(Bg, q), params.E, params.nu)
        return params.scale * jnp.einsum("gijr,gij->rg", Bg, wq[:, None, None] * P)

    return np.array([one(jnp.asarray(q)) for q in Q])


def _stack_scaled(g):
    """(k, r, n) -> (k r, n) with each state's rows scaled to unit total (equal weight per state)."""
    tot = np.linalg.norm(g.sum(axis=2), axis=1)
    ok = tot > 0
    return (g[ok] / tot[ok, None, None]).reshape(-1, g.shape[2])


def build_reduced(model: Model, spec: est.InverseSpec, params: Params, n_samples: int = 48,
                  fraction: float = 1.0, pod_tol: float = 1e-4, ecsw_tol: float = 1e-3, seed: int = 0,
                  samples: np.ndarray | None = None, n_predictors: int = 256, progress: bool = True) -> ReducedModel:
    """Train a reduced model for the inverse problem `spec` at the material of `params`.

    samples: (k, n_act) actuation values to train on, e.g. a recording's (default:
    `sample_actuation` of n_samples at `fraction` of the box); samples whose full-order
    equilibrium does not converge are skipped; pod_tol: relative projection error of the
    snapshots (states and unit-normalised sensitivities) the basis must reach [-]; ecsw_tol:
    relative error of the fitted reduced internal forces on the training states [-];
    n_predictors: further samples whose reduced equilibria, with rest's and the training
    samples', are kept as the batched estimator's predictors (`with_predictors`): a quarter
    each in the box scaled by 1/8, 1/4, 1/2 and 1 about zero load (`predictor_samples`).
    """
    if np.any(np.asarray(model.u_fixed) != 0):
        raise ValueError("build_reduced: the model holds nodes at non-zero prescribed displacements, which the "
                         "reduced basis (of the free dofs about zero) does not carry; use the full model")
    if samples is None:
        samples = sample_actuation(spec, n_samples, fraction, seed)
    samples = np.asarray(samples, float)
    if samples.ndim != 2 or samples.shape[1] != spec.n:
        raise ValueError(f"samples must have shape (k, {spec.n}) for actuators {spec.actuators}, got {samples.shape}")
    U, X, solved = _snapshots(model, spec, params, samples, progress)
    cols = np.concatenate([U, X.transpose(0, 2, 1).reshape(-1, U.shape[1])])
    norms = np.linalg.norm(cols, axis=1)
    cols = cols[norms > 0] / norms[norms > 0, None]
    _, sv, Vt = np.linalg.svd(cols, full_matrices=False)
    tail = np.sqrt(np.maximum(1.0 - np.cumsum(sv ** 2) / np.sum(sv ** 2), 0.0))
    r = int(np.argmax(tail <= pod_tol)) + 1 if np.any(tail <= pod_tol) else len(sv)
    V = Vt[:r].T
    # ECSW on the projected states (what the reduced model will see), rest excluded
    points, point_w, ecsw_err = ecsw_select(_stack_scaled(_point_forces(model, params, _full_basis(model, V), U @ V)),
                                            ecsw_tol)
    static = ReducedStatic(n_modes=r, n_points=len(points), pod_error=float(tail[r - 1]),
                           ecsw_error=ecsw_err, n_snapshots=len(U),
                           info=dict(samples=len(samples), converged=len(U), singular_values=sv[:r + 5].tolist()))
    rm = assemble_reduced(model, V, points, point_w, static)
    return with_predictors(rm, spec, params, np.concatenate([samples, predictor_samples(spec, n_predictors, fraction,
                                                                                      seed + 1)]), progress)


def predictor_samples(spec: est.InverseSpec, n: int, fraction: float = 1.0, seed: int = 1) -> np.ndarray:
    """(n + 1, n_act) actuation values for the batched estimator's predictors: zero load, and
    n/4 each uniform in the box scaled by 1/8, 1/4, 1/2 and 1 of `fraction` -- denser near
    zero load, where most of a recording's frames are: a frame whose nearest snapshot holds a
    much larger load needs damped Gauss-Newton steps (measured on the strip: 4 iterations a
    frame instead of 10-20)."""
    parts = [sample_actuation(spec, n // 4 + (i < n % 4), f * fraction, seed + i)
             for i, f in enumerate((0.125, 0.25, 0.5, 1.0))]
    return np.concatenate([np.zeros((1, spec.n))] + parts)


def with_predictors(rm: ReducedModel, spec: est.InverseSpec, params: Params, samples: np.ndarray,
                    progress: bool = False) -> ReducedModel:
    """rm with reduced equilibria and their sensitivities dq/dlam at the actuation samples
    (k, n_act) [Pa, N] (params' material) kept as the batched estimator's predictors
    (`fem_jax.batch`); samples whose reduced equilibrium does not converge are skipped. Each
    solve is warm-started from the nearest solved sample."""
    from tqdm import tqdm
    samples = np.asarray(samples, float)
    response = jax.jit(lambda p, q: reduced_response(rm, spec, p, q)[2])
    span = np.maximum(np.asarray(spec.upper) - np.asarray(spec.lower), 1e-300)
    Q, X, solved = [], [], []
    for lam in tqdm(samples, desc="reduced model: predictors", unit="solve", disable=not progress, file=sys.stderr):
        p = est.with_actuation(rm.full, spec, params, jnp.asarray(lam))
        q0 = Q[int(np.argmin([np.linalg.norm((lam - s) / span) for s in solved]))] if solved else None
        res = reduced_equilibrium(rm, p, q0)
        if not bool(res.converged) and q0 is not None:
            res = reduced_equilibrium(rm, p)
        if bool(res.converged):
            Q.append(np.asarray(res.u))
            X.append(np.asarray(response(p, res.u)))
            solved.append(lam)
    r = rm.V.shape[1]
    return dataclasses.replace(rm, snap_q=jnp.asarray(np.array(Q).reshape(-1, r)),
                               snap_lam=jnp.asarray(np.array(solved).reshape(-1, spec.n)),
                               snap_dq=jnp.asarray(np.array(X).reshape(-1, r, spec.n)),
                               snap_material=jnp.asarray([float(params.E), float(params.scale)]))


# ---------------------------------------------------------------- the estimator on the reduced model


def effector_displacements(rm: ReducedModel, q: jax.Array, name: str) -> jax.Array:
    """(k, n_en, 3) [m] displacements of the elements holding point set `name` at q (no full
    state assembled)."""
    return jnp.einsum("kair,r->kai", rm.eff_V[name], q)


def reduced_readout(rm: ReducedModel, spec: est.InverseSpec, q: jax.Array) -> jax.Array:
    """The effector readout (m,) of the reduced state q."""
    return est.readout_local(rm.full, spec, effector_displacements(rm, q, spec.effector))


def actuation_rhs(rm: ReducedModel, spec: est.InverseSpec, params: Params, q: jax.Array) -> jax.Array:
    """dr/dlam (r, n_act) at q [N/Pa, N/N]: the actuators enter only the load terms, so this
    differentiates those alone."""
    lam0 = est.actuation_of(rm.full, spec, params)
    return jax.jacfwd(lambda l: jax.grad(load_energy, argnums=1)(rm, q, est.with_actuation(rm.full, spec, params, l)))(lam0)


def reduced_response(rm: ReducedModel, spec: est.InverseSpec, params: Params, q: jax.Array):
    """(readout (m,), W (m, n_act), dq/dlam (r, n_act), K_r (r, r)) at a reduced equilibrium q.
    The actuators enter only the non-body terms, so dr/dlam differentiates those alone."""
    dr = actuation_rhs(rm, spec, params, q)
    K = reduced_tangent(rm, q, params)
    Xq = -jnp.linalg.solve(K, dr)
    J = jax.jacfwd(lambda z: reduced_readout(rm, spec, z))(q)  # (m, r): r is small
    return reduced_readout(rm, spec, q), J @ Xq, Xq, K


@partial(jax.jit, static_argnums=(1,))
def estimate_reduced_jit(rm: ReducedModel, spec: est.InverseSpec, params: Params, target, known_values, u0,
                         lam0) -> est.EstimateResult:
    """One frame on the reduced model (jitted; see `inv.estimate`, which dispatches here): the
    same Gauss-Newton QP iterations. u0 and the result's u are full (n_free,) states."""
    model = rm.full
    opts = spec.newton

    def equilibrate(lam, q, _):
        # dense Newton steps from the prediction (an r x r tangent is cheap to refresh; chord
        # steps on the last one stall on the strip -- measured slower); the globalised Newton
        # loop if they stall, then from rest
        p = est.with_actuation(model, spec, params, lam)
        # ||f_ext||: the body's forces vanish at q = 0, the other terms' gradient is cheap
        tol = opts.rtol * jnp.linalg.norm(jax.grad(load_energy, argnums=1)(rm, jnp.zeros_like(q), p))
        q, rn = est.local_steps(lambda z: reduced_residual(rm, z, p),
                                lambda z, r: jnp.linalg.solve(reduced_tangent(rm, z, p), r), q, tol)
        res = jax.lax.cond(rn <= tol, lambda: fsolver.EquilibriumResult(q, 0, rn, True, 1.0),
                           lambda: reduced_newton(rm, p, q, opts))
        res = jax.lax.cond(res.converged, lambda: res, lambda: reduced_newton(rm, p, jnp.zeros_like(q), opts))
        return res.u, res.converged

    def response(lam, q):
        d, W, Xq, _ = reduced_response(rm, spec, est.with_actuation(model, spec, params, lam), q)
        return d, W, Xq, ()  # nothing to carry: equilibrate refreshes its own tangents

    q0 = rm.V.T @ u0
    rest = reduced_readout(rm, spec, jnp.zeros_like(q0))
    q, lam, k, status, e = est.gauss_newton(spec, est.regulariser_weights(spec, params), target, known_values, q0,
                                            lam0, (), rest, equilibrate, response)
    markers = embedded_positions(model, "markers", effector_displacements(rm, q, "markers"))
    return est.EstimateResult(lam, rm.V @ q, markers, e, k, status)


# ---------------------------------------------------------------- its error, measured


def error_over_box(rm: ReducedModel, spec: est.InverseSpec, params: Params, n: int = 16, seed: int = 7,
                   fraction: float = 1.0, progress: bool = False, full_model: Model | None = None) -> dict:
    """The reduced estimator's distance to the full model over the estimator's box: at n
    actuation values uniform in spec's box scaled by `fraction` (seed 7, not the training's 0
    nor the predictors' 1 and on), the full model's equilibrium and readout are the truth; the
    reduced model estimates the frame from that readout and the known actuators' values.

    Returns markers_max_pct_of_length (largest marker distance over samples and markers, % of
    the body's length along x), unknown_max_abs (per unknown actuator: largest |estimate -
    true| [Pa or N]), the per-sample figures, and how many full or reduced solves failed (a
    failed sample is counted, never dropped silently). full_model: the full model the reduced
    one stands for (default rm.full; a reduced model whose pad load was re-pointed stands for
    the full model re-pointed the same way)."""
    from tqdm import tqdm
    model = rm.full if full_model is None else full_model
    known = np.array(spec.known)
    length = float(np.ptp(np.asarray(model.nodes)[:, 0]))
    marker_pct, unknown_err, failed = [], [], []
    for lam in tqdm(sample_actuation(spec, n, fraction, seed), desc="reduced model: error over the box",
                    unit="sample", disable=not progress, file=sys.stderr):
        full = fsolver.equilibrium(model, est.with_actuation(model, spec, params, jnp.asarray(lam)))
        if not bool(full.converged):
            failed.append(dict(actuation=lam.tolist(), failed="full"))
            continue
        U = full_displacement(model, full.u)
        res = inv.estimate(rm, spec, params, inv.readout(model, spec, U), lam[known])
        if int(res.status) != inv.CONVERGED:
            failed.append(dict(actuation=lam.tolist(), failed=inv.STATUS_NAMES[int(res.status)]))
            continue
        d = np.linalg.norm(np.asarray(res.markers) - np.asarray(effector_positions(model, U, "markers")), axis=1)
        marker_pct.append(100 * float(d.max()) / length)
        unknown_err.append(np.abs(np.asarray(res.lam) - lam)[~known])
    unknown_err = np.array(unknown_err).reshape(-1, int((~known).sum()))
    names = [a for a, k in zip(spec.actuators, spec.known) if not k]
    return dict(samples=n, seed=seed, fraction=fraction, failed=failed,
                markers_max_pct_of_length=max(marker_pct, default=float("nan")),
                unknown_max_abs={a: float(unknown_err[:, i].max()) if len(unknown_err) else float("nan")
                                 for i, a in enumerate(names)},
                per_sample=dict(markers_pct_of_length=marker_pct, unknown_abs=unknown_err.tolist()))


# ---------------------------------------------------------------- on disk, under a fingerprint

# part of every fingerprint: bump it when `build_reduced`'s algorithm or defaults change, so that
# cached and shipped models (meshes/reduced/) are retrained, not used
REDUCED_FORMAT = "fem_jax.reduced/1"
# the ReducedModel's own arrays (`full` is rebuilt from the device; eff_V is a dict)
_ARRAYS = ("V", "gp_B", "gp_w", "vol_1", "vol_2", "vol_3", "bar_x0", "bar_V", "pad_r", "grav_r",
           "snap_q", "snap_lam", "snap_dq", "snap_material")


def fingerprint(model: Model, spec: est.InverseSpec, params: Params, options: dict) -> str:
    """sha256 (hex) of everything a trained reduced model depends on: every array of the full
    model (mesh, quadrature, held dofs, pads, constraint layer, chamber, effectors), its
    material law and set names, the params it was trained at, the inverse problem it was
    trained for (actuators, bounds, readout) and the training options (JSON-able dict). A
    change of any of them gives another fingerprint: a stale model is never loaded."""
    h = hashlib.sha256(REDUCED_FORMAT.encode())
    for leaf in jax.tree_util.tree_leaves((model, params)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    st = model.static
    h.update(repr((st.material, st.pad_names, st.effector_names, st.n_free, spec)).encode())
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    return h.hexdigest()


def save_reduced(path, rm: ReducedModel, fp: str) -> Path:
    """Write rm to path (.npz, atomically) under the fingerprint fp (`fingerprint` of what it was
    trained from): plain arrays and JSON, nothing pickled. The full model is not stored (it is
    rebuilt from its device file and checked against fp on loading)."""
    import io
    from .files import atomic_write

    s = rm.static
    meta = dict(format=REDUCED_FORMAT, fingerprint=fp, eff_names=sorted(rm.eff_V),
                static=dict(n_modes=s.n_modes, n_points=s.n_points, pod_error=s.pod_error,
                            ecsw_error=s.ecsw_error, n_snapshots=s.n_snapshots, info=s.info))
    arrays = {k: np.asarray(getattr(rm, k)) for k in _ARRAYS}
    arrays.update({f"eff_V.{k}": np.asarray(v) for k, v in rm.eff_V.items()})
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    return atomic_write(path, buf.getvalue())


def load_reduced(path, model: Model, fp: str) -> ReducedModel | None:
    """The reduced model stored at path if it was trained from exactly what fp fingerprints
    (model is its full model), else None: absent, stale (another fingerprint) or unreadable
    -- the caller trains a new one. Never unpickles (a crafted file cannot run code)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(z["meta"].tobytes().decode())
            if meta.get("format") != REDUCED_FORMAT or meta.get("fingerprint") != fp:
                return None
            arrays = {k: jnp.asarray(z[k]) for k in _ARRAYS}
            eff_V = {k: jnp.asarray(z[f"eff_V.{k}"]) for k in meta["eff_names"]}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if arrays["V"].shape[0] != model.static.n_free:
        return None
    return ReducedModel(full=model, eff_V=eff_V, inert=jnp.zeros(arrays["V"].shape[1]),
                        static=ReducedStatic(**meta["static"]), **arrays)


# reduced models shipped with the repository (meshes/reduced/, written by `python -m
# experiments.ship_reduced`): read under the same fingerprint rule as a cache, never written
# by a run; a stale one (its device, law or training changed since) is simply not found
SHIPPED_REDUCED_DIR = Path(__file__).resolve().parent.parent / "meshes" / "reduced"


def reduced_file(name: str, fp: str) -> str:
    """The file name a reduced model trained under fingerprint fp is kept as."""
    return f"{name}_{fp[:16]}.npz"


def cached_reduced(directory, name: str, model: Model, spec: est.InverseSpec, params: Params, options: dict,
                   train, shipped=SHIPPED_REDUCED_DIR) -> ReducedModel:
    """The reduced model `train()` would build from (model, spec, params, options): read from
    shipped/<name>_<fingerprint[:16]>.npz or directory/<same name> when one was saved there
    under the same fingerprint, else trained and saved in directory (directory None: nothing
    saved; shipped None: the shipped models are not looked at)."""
    fp = fingerprint(model, spec, params, options)
    file = reduced_file(name, fp)
    for d in (shipped, directory):
        rm = None if d is None else load_reduced(Path(d) / file, model, fp)
        if rm is not None:
            return rm
    rm = train()
    if directory is not None:
        save_reduced(Path(directory) / file, rm, fp)
    return rm
