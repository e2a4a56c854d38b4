#!/usr/bin/env python
"""Benchmark-only reference: solve an npz cantilever mesh with jax-fem.

Runs under the isolated venv built by setup_env.sh, never under the project
venv:

    .jaxfem-venv/bin/python experiments/jaxfem/solve_npz.py MESH.npz [--repeats 5]
    .jaxfem-venv/bin/python experiments/jaxfem/solve_npz.py --write-test-mesh OUT.npz [--tet4]

MESH.npz keys: nodes (N,3) [m]; cells (M,10) TET10 in VTK node order, or (M,4)
TET4; clamped (K,) node ids fixed in x,y,z; load_face_x (plane of the loaded
end face); traction (3,) [Pa] dead load on that face; E [Pa]; nu.

Prints a single JSON line on stdout (everything else goes to stderr).
Large dead loads are applied by adaptive load stepping (see solve_path).
"""
import argparse
import contextlib
import io
import json
import logging
import os
import statistics
import sys
import time

import numpy as onp

import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as np

# jax_fem prints an ASCII-art banner to stdout on import; keep stdout for JSON.
with contextlib.redirect_stdout(io.StringIO()):
    from jax_fem.basis import get_elements
    from jax_fem.generate_mesh import Mesh
    from jax_fem.problem import Problem
    from jax_fem.solver import ad_wrapper, solver
import basix

# jax-fem logs every Newton step at DEBUG level, which costs time; set
# JAXFEM_DEBUG=1 to see its residual history on stderr.
logging.getLogger("jax_fem").setLevel(
    logging.DEBUG if os.environ.get("JAXFEM_DEBUG") else logging.WARNING)


def jaxfem_version():
    from importlib.metadata import version
    return version("jax-fem")


# --------------------------------------------------------------------------
# Node ordering
# --------------------------------------------------------------------------
# Reference-tetrahedron coordinates of the VTK nodes (VTK_TETRA /
# VTK_QUADRATIC_TETRA).  Edge midpoints in VTK order: (0,1),(1,2),(0,2),(0,3),
# (1,3),(2,3).
_VTK_TET_CORNERS = onp.array([[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]])
_VTK_TET10_EDGES = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]


def vtk_reference_points(n_nodes):
    if n_nodes == 4:
        return _VTK_TET_CORNERS.copy()
    mids = [0.5 * (_VTK_TET_CORNERS[a] + _VTK_TET_CORNERS[b]) for a, b in _VTK_TET10_EDGES]
    return onp.vstack([_VTK_TET_CORNERS, mids])


def vtk_to_jaxfem_permutation(ele_type):
    """perm such that cells_jaxfem = cells_vtk[:, perm].

    jax-fem tabulates basix shape functions and reorders them with its own
    `re_order` table, so local node i of a jax-fem cell must sit at basix
    reference point points[re_order[i]].  Deriving the permutation from the
    reference coordinates (instead of hard-coding it) makes a wrong ordering
    impossible to miss: it raises instead of silently producing garbage.
    """
    family, cell, _, _, degree, re_order = get_elements(ele_type)
    expected = basix.create_element(family, cell, degree).points[re_order]
    vtk_pts = vtk_reference_points(len(re_order))
    dist = onp.linalg.norm(expected[:, None, :] - vtk_pts[None, :, :], axis=-1)
    perm = dist.argmin(axis=1)
    if not (onp.allclose(dist.min(axis=1), 0.0, atol=1e-12)
            and len(set(perm.tolist())) == len(perm)):
        raise RuntimeError(f"cannot map VTK node order onto jax-fem {ele_type}")
    return perm


# --------------------------------------------------------------------------
# Problem definition
# --------------------------------------------------------------------------
class NewtonStalled(RuntimeError):
    pass


class NeoHookeanDeadLoad(Problem):
    """Compressible Neo-Hookean solid with a dead traction on one face.

    E is a per-quadrature-point internal variable (not a Python constant)
    because that is the only route by which jax-fem's ad_wrapper can
    differentiate the solution with respect to it.  The traction is likewise a
    surface internal variable: jax-fem jits its kernels once, so a constant
    captured in the surface map could not be changed between load steps.
    """

    def custom_init(self, nu, max_newton):
        self.nu = float(nu)
        self.max_newton = max_newton
        self.newton_calls = 0
        self.assemblies = 0  # never reset: includes cut-back attempts

    def get_tensor_map(self):
        nu = self.nu

        def psi(F, E):
            mu = E / (2.0 * (1.0 + nu))
            lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
            J = np.linalg.det(F)
            I1 = np.sum(F * F)
            lnJ = np.log(J)
            return 0.5 * mu * (I1 - 3.0 - 2.0 * lnJ) + 0.5 * lam * lnJ ** 2

        dpsi_dF = jax.grad(psi)

        def first_piola(u_grad, E):
            return dpsi_dF(u_grad + np.eye(3), E)

        return first_piola

    def get_surface_maps(self):
        # jax-fem adds  +int(map(u,x) . v) dA  to the residual R(u) = 0, so an
        # applied traction t enters with a minus sign.
        def dead_traction(u, x, t):
            return -t
        return [dead_traction]

    def set_params(self, E):
        fe = self.fes[0]
        self.internal_vars = [E * np.ones((fe.num_cells, fe.num_quads))]

    def set_traction(self, t):
        shape = (len(self.boundary_inds_list[0]), self.fes[0].num_face_quads, 3)
        self.internal_vars_surfaces = [[np.broadcast_to(np.asarray(t), shape)]]

    def newton_update(self, sol_list):
        # jax-fem's Newton loop has no iteration cap and does not report its
        # count; this hook gives both (one call per residual+tangent build,
        # one more for the initial residual and one in the adjoint pass).
        self.newton_calls += 1
        self.assemblies += 1
        if self.newton_calls > self.max_newton + 2:
            raise NewtonStalled(f"no convergence in {self.max_newton} Newton iterations")
        return super().newton_update(sol_list)


# --------------------------------------------------------------------------
# Test mesh: Kuhn-split hex grid cantilever
# --------------------------------------------------------------------------
def write_test_mesh(path, tet4=False, L=0.12, b=0.01, h=0.002, n=(12, 2, 1),
                    E=30e6, nu=0.45, force=0.5):
    nx, ny, nz = n
    xs, ys, zs = (onp.linspace(0, L, nx + 1), onp.linspace(0, b, ny + 1),
                  onp.linspace(0, h, nz + 1))
    X, Y, Z = onp.meshgrid(xs, ys, zs, indexing="ij")
    nodes = onp.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    vid = onp.arange(len(nodes)).reshape(nx + 1, ny + 1, nz + 1)

    # Kuhn split: one tet per axis permutation, walking from the (0,0,0)
    # corner to the (1,1,1) corner, so all six share that main diagonal and
    # neighbouring cells conform.
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                for p in perms:
                    c = onp.array([i, j, k])
                    tet = [vid[tuple(c)]]
                    for ax in p:
                        c = c.copy()
                        c[ax] += 1
                        tet.append(vid[tuple(c)])
                    tets.append(tet)
    tets = onp.array(tets)
    # Positive orientation (VTK convention) so every Jacobian is positive.
    a, b_, c_, d = (nodes[tets[:, q]] for q in range(4))
    neg = onp.einsum("ij,ij->i", onp.cross(b_ - a, c_ - a), d - a) < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()

    cells = tets
    if not tet4:
        edge_id = {}
        extra = []
        mids = onp.empty((len(tets), 6), dtype=onp.int64)
        for e, tet in enumerate(tets):
            for m, (p, q) in enumerate(_VTK_TET10_EDGES):
                key = (min(tet[p], tet[q]), max(tet[p], tet[q]))
                if key not in edge_id:
                    edge_id[key] = len(nodes) + len(extra)
                    extra.append(0.5 * (nodes[key[0]] + nodes[key[1]]))
                mids[e, m] = edge_id[key]
        nodes = onp.vstack([nodes, onp.array(extra)])
        cells = onp.hstack([tets, mids])

    clamped = onp.flatnonzero(onp.isclose(nodes[:, 0], 0.0))
    traction = onp.array([0.0, 0.0, -force / (b * h)])
    onp.savez(path, nodes=nodes, cells=cells, clamped=clamped,
              load_face_x=L, traction=traction, E=E, nu=nu)
    I = b * h ** 3 / 12
    print(f"wrote {path}: {len(nodes)} nodes, {len(cells)} cells "
          f"({'TET4' if tet4 else 'TET10'}); Euler-Bernoulli tip "
          f"uz = {-force * L ** 3 / (3 * E * I):.6g} m", file=sys.stderr)


# --------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------
def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, 1e3 * (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mesh", help="input npz (or output path with --write-test-mesh)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rel-tol", type=float, default=1e-8,
                    help="Newton stop: ||R|| <= rel_tol * ||f_ext|| (full load)")
    ap.add_argument("--abs-tol", type=float, default=0.0,
                    help="floor for the Newton threshold [N], for loads so small "
                         "that rel-tol falls below round-off")
    ap.add_argument("--max-newton", type=int, default=25,
                    help="per load step; more counts as divergence and cuts the step")
    ap.add_argument("--load-steps", type=int, default=1,
                    help="initial number of load increments (adapted on divergence)")
    ap.add_argument("--easy-iters", type=int, default=5,
                    help="double the increment after a step converging in at most this many "
                         "iterations (0: never grow, i.e. fixed steps unless cut back)")
    ap.add_argument("--min-increment", type=float, default=1e-4,
                    help="give up once the load increment shrinks below this fraction")
    ap.add_argument("--no-grad", action="store_true", help="skip the adjoint gradient timing")
    ap.add_argument("--check-grad", action="store_true",
                    help="also compare d(tip)/dE to a central finite difference")
    ap.add_argument("--write-test-mesh", action="store_true",
                    help="write the 12x2x1 Kuhn-split cantilever test mesh to MESH and exit")
    ap.add_argument("--tet4", action="store_true", help="with --write-test-mesh: TET4 cells")
    ap.add_argument("--force", type=float, default=0.5,
                    help="with --write-test-mesh: total end load [N] in -z")
    args = ap.parse_args()

    if args.write_test_mesh:
        write_test_mesh(args.mesh, tet4=args.tet4, force=args.force)
        return

    d = onp.load(args.mesh)
    nodes = onp.asarray(d["nodes"], dtype=onp.float64)
    cells_vtk = onp.asarray(d["cells"], dtype=onp.int64)
    clamped = onp.asarray(d["clamped"], dtype=onp.int64)
    load_x = float(d["load_face_x"])
    traction = onp.asarray(d["traction"], dtype=onp.float64)
    E0, nu = float(d["E"]), float(d["nu"])

    ele_type = {4: "TET4", 10: "TET10"}[cells_vtk.shape[1]]
    perm = vtk_to_jaxfem_permutation(ele_type)
    cells = cells_vtk[:, perm]

    # Geometric tolerance for picking the load face, relative to model size.
    tol = 1e-8 * float(onp.ptp(nodes, axis=0).max())
    face_nodes = onp.flatnonzero(onp.abs(nodes[:, 0] - load_x) <= tol)
    # A lookup mask (not np.isin) keeps jax-fem's vmapped node test O(N).
    clamped_mask = np.zeros(len(nodes), dtype=bool).at[clamped].set(True)
    is_clamped = lambda x, ind: clamped_mask[ind]
    zero = lambda x: 0.0
    dirichlet = [[is_clamped] * 3, [0, 1, 2], [zero] * 3]
    on_load_face = lambda x: np.isclose(x[0], load_x, atol=tol, rtol=0.0)

    t0 = time.perf_counter()
    problem = NeoHookeanDeadLoad(
        mesh=Mesh(nodes, cells, ele_type=ele_type), vec=3, dim=3,
        ele_type=ele_type, dirichlet_bc_info=dirichlet,
        location_fns=[on_load_face],
        additional_info=(nu, args.max_newton))
    setup_ms = 1e3 * (time.perf_counter() - t0)

    # Cheap guards against a broken mesh/ordering: inverted or mis-ordered
    # cells give non-positive Jacobians or a wrong volume; a missed load face
    # gives zero area.
    fe = problem.fes[0]
    if not (fe.JxW > 0).all():
        raise RuntimeError("non-positive Jacobian: check cell orientation/ordering")
    volume = float(fe.JxW.sum())
    face_area = float(problem.nanson_scale[0].sum())
    if face_area <= 0.0:
        raise RuntimeError(f"no faces found on plane x = {load_x}")

    E = np.asarray(E0, dtype=np.float64)
    # One absolute stopping threshold for every load step: rel_tol times the
    # full-load external force norm ||R(u=0)||.  (jax-fem's own rel_tol is
    # relative to each step's starting residual, which for a load increment
    # is tiny and can sit below round-off.)  With one step this is exactly
    # jax-fem's rel_tol criterion, since R(0) is then the first residual.
    problem.set_params(E)
    problem.set_traction(traction)
    r0 = problem.compute_residual([np.zeros((len(nodes), 3))])[0].at[clamped].set(0.0)
    f_ext_norm = float(np.linalg.norm(r0))
    newton_tol = max(args.rel_tol * f_ext_norm, args.abs_tol)
    base_opts = {"umfpack_solver": {}, "rel_tol": 0.0, "tol": newton_tol}

    def tip(sol):
        return np.mean(sol[face_nodes], axis=0)

    def solve_path(E):
        """Dead-load continuation to full load (jax-fem has none of its own).

        Starts with increments of 1/--load-steps, halves an increment whose
        Newton solve diverges (NaN, i.e. J <= 0 somewhere) or stalls, and
        grows it again after easy steps.  Deterministic for given inputs.
        """
        problem.set_params(E)
        lam, dlam, sol = 0.0, 1.0 / args.load_steps, None
        iters, cutbacks = [], 0
        while lam < 1.0:
            trial = min(lam + dlam, 1.0)
            problem.set_traction(traction * trial)
            opts = base_opts if sol is None else dict(base_opts, initial_guess=[sol])
            problem.newton_calls = 0
            try:
                new = solver(problem, opts)[0]
            except (AssertionError, NewtonStalled):  # jax-fem asserts on NaN
                cutbacks += 1
                dlam *= 0.5
                if dlam < args.min_increment:
                    raise RuntimeError(
                        f"continuation stalled at load factor {lam:.4g}: Newton keeps "
                        "diverging, or rel_tol*||f_ext|| is below the residual's "
                        "round-off floor (tiny loads: loosen --rel-tol or set --abs-tol)"
                    ) from None
                continue
            sol, lam = new, trial
            iters.append(problem.newton_calls - 1)
            if iters[-1] <= args.easy_iters:
                dlam *= 2.0
        return jax.block_until_ready(sol), iters, cutbacks

    (sol, iters, cutbacks), first_ms = timed(lambda: solve_path(E))  # warm-up incl. JIT
    problem.assemblies = 0
    fwd_times = [timed(lambda: solve_path(E))[1] for _ in range(args.repeats)]
    assemblies_per_solve = problem.assemblies // max(args.repeats, 1)
    tip_disp = onp.asarray(tip(sol))

    out = {
        "jaxfem_version": jaxfem_version(),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "linear_solver": "umfpack_solver (scipy.sparse.linalg.spsolve)",
        "ele_type": ele_type,
        "n_nodes": int(len(nodes)),
        "n_cells": int(len(cells)),
        "dofs": int(3 * len(nodes) - 3 * len(onp.unique(clamped))),
        "dofs_kind": "free (3*nodes - clamped dofs); jax-fem itself solves all dofs with row elimination",
        "dofs_total": int(3 * len(nodes)),
        "setup_ms": round(setup_ms, 2),
        "first_solve_ms": round(first_ms, 2),
        "forward_ms": round(statistics.median(fwd_times), 2),
        "forward_ms_all": [round(t, 2) for t in fwd_times],
        "load_steps": len(iters),
        "load_cutbacks": cutbacks,
        "newton_iters": int(sum(iters)),
        "newton_iters_per_step": iters,
        "assemblies_per_solve": assemblies_per_solve,
        "ms_per_assembly_and_solve": round(statistics.median(fwd_times) / max(assemblies_per_solve, 1), 2),
        "rel_tol": args.rel_tol,
        "newton_tol_N": newton_tol,
        "newton_criterion": "||R|| <= rel_tol * ||f_ext(full load)|| in every load step",
        "tip_disp_m": tip_disp.tolist(),
        "volume_m3": volume,
        "load_face_area_m2": face_area,
        "applied_force_N": (traction * face_area).tolist(),
    }

    if args.no_grad:
        out.update(grad_ms=None, grad_note="skipped (--no-grad)")
    else:
        # The implicit adjoint only needs the final equilibrium, so the
        # continuation runs outside AD and its converged state seeds
        # ad_wrapper's solve, which then stops after one residual check.
        # ad_wrapper keeps a reference to final_opts, hence the mutation.
        final_opts = dict(base_opts)
        fwd_pred = ad_wrapper(problem, solver_options=final_opts,
                              adjoint_solver_options={"umfpack_solver": {}})

        def objective(E):
            problem.newton_calls = 0
            return np.sum(tip(fwd_pred(E)[0]))

        value_and_grad = jax.value_and_grad(objective)

        def forward_and_grad(E):
            final_opts["initial_guess"] = [solve_path(E)[0]]
            problem.set_traction(traction)
            return jax.block_until_ready(value_and_grad(E))

        (_, g), _ = timed(lambda: forward_and_grad(E))  # warm-up
        grad_times = [timed(lambda: forward_and_grad(E))[1] for _ in range(args.repeats)]
        out.update(grad_ms=round(statistics.median(grad_times), 2),
                   grad_ms_all=[round(t, 2) for t in grad_times],
                   grad_note="full forward solve + jax-fem ad_wrapper implicit adjoint "
                             "(one tangent assembly + SuperLU solve + VJP in E); "
                             "objective = sum of mean load-face displacement",
                   dtip_dE=float(g))
        if args.check_grad:
            # Relative step balances truncation against the Newton tolerance.
            dE = 1e-4 * E0
            fp, fm = (float(np.sum(tip(solve_path(E + s * dE)[0]))) for s in (1, -1))
            fd = (fp - fm) / (2 * dE)
            out.update(dtip_dE_fd=fd, grad_rel_err=abs(float(g) - fd) / abs(fd))

    print(json.dumps(out))


if __name__ == "__main__":
    main()
