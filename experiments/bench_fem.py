"""Benchmark of the forward solve and its implicit gradient on each device.

    python -m experiments.bench_fem [--repeats 15] [--devices strip finger finger_bellows]
                                    [--skip-reference] [--max-reference-dofs 400000]
                                    [--skip-jaxfem] [--skip-reduced]

Prints one JSON object per device and writes them to results/bench_fem.json (atomically, keyed
by device; experiments.joint_identification reads its finger's discretisation error there):
dofs, element, forward_ms (median Newton solve to convergence from the undeformed state at the
nominal load, after a warm-up compile), forward_grad_ms (forward plus the gradient of the tip
position w.r.t. E, nu and the loads), newton_iters, rss_mb; the mesh's accuracy at the nominal
load: the tip deflection on nested refinements of the default mesh (every grid cell split into
2^3 and, while the estimated DOFs stay under --max-reference-dofs, 3^3 cells) --
discretization_err_pct is the default mesh's distance to the finest of them (>= 7x the DOFs:
the reference a body with sharp re-entrant inner corners allows, where convergence is of
order ~1), and with three meshes the Richardson extrapolation, its order and
err_vs_extrapolated_pct are reported beside it; reduced_forward_ms (the same solve, from rest,
on the reduced model of the deployment estimator -- fem_jax.reduced, trained as
dv.reduced_training says -- with its tip error against the full model) and, on the strip row,
jaxfem_forward_ms (same mesh, Neo-Hookean material and load in jax-fem, run in its own
environment made by experiments/jaxfem/setup_env.sh; null with a reason when that
environment is absent).
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fem_jax as fj  # noqa: E402
from fem_jax import devices as dv  # noqa: E402
from fem_jax.files import write_json  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _refined(device: str, k: int):
    """The device's model on its default mesh with every grid cell split into k^3 (nested)."""
    return dv.device_model(dv.load(device), refine=k)


def _tip_displacement(model, U):
    """Displacement (3,) [m] of the tip point at nodal displacement U (n_nodes, 3)."""
    return (fj.effector_positions(model, U, "tip") - fj.effector_positions(model, jnp.zeros_like(U), "tip"))[0]


def _tip_deflection(model, params):
    res, U = fj.solve_full(model, params)
    return float(jnp.linalg.norm(_tip_displacement(model, U))), res


def richardson(values, refinements=(1.0, 2.0, 3.0)):
    """Extrapolate u(h) = u* + C h^p from three meshes with cell sizes h0 / refinements.

    Returns (u*, p); p solves (u1 - u2) / (u2 - u3) = (1 - r2^-p) / (r2^-p - r3^-p)."""
    from scipy.optimize import brentq
    u1, u2, u3 = values
    _, r2, r3 = refinements
    ratio = (u1 - u2) / (u2 - u3)
    f = lambda p: (1 - r2 ** -p) / (r2 ** -p - r3 ** -p) - ratio
    if not (f(0.05) < 0 < f(8.0)):  # not monotone convergence: no order to estimate
        return None, None
    p = brentq(f, 0.05, 8.0)
    C = (u2 - u3) / (r2 ** -p - r3 ** -p)
    return u3 - C * r3 ** -p, p


def _median_ms(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(1e3 * (time.perf_counter() - t))
    return float(np.median(times))


def _jaxfem(model, params) -> tuple[float | None, str | None]:
    py = ROOT / ".jaxfem-venv" / "bin" / "python"
    if not py.exists():
        return None, "jax-fem environment absent: run experiments/jaxfem/setup_env.sh"
    mesh = model.static.mesh
    length, width, thickness = np.ptp(mesh.nodes, axis=0)  # the strip: a box
    with tempfile.TemporaryDirectory() as d:
        npz = Path(d) / "mesh.npz"
        force = float(params.forces[-1])
        np.savez(npz, nodes=mesh.nodes, cells=mesh.cells, clamped=mesh.node_sets["clamped"],
                 load_face_x=length, traction=np.array([0.0, 0.0, -force / (width * thickness)]),
                 E=float(params.E), nu=float(params.nu))
        # --abs-tol: jax-fem's residual has a higher round-off floor than rel_tol * |f_ext| here
        out = subprocess.run([str(py), str(ROOT / "experiments" / "jaxfem" / "solve_npz.py"), str(npz), "--abs-tol", "1e-10"],
                             capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        return None, "jax-fem run failed: " + out.stderr.strip().splitlines()[-1][:200]
    row = json.loads(out.stdout.strip().splitlines()[-1])
    return row.get("forward_ms"), None


def _reduced_forward(device: str, model, params, u_full, repeats: int) -> dict:
    """The nominal solve from rest on the deployment estimator's reduced model (trained on its
    inverse problem's actuation box; a device solving for all its contact pads at once, the strip,
    on all of its pads, six): time and tip error against the full model's solution u_full (n_free,)."""
    from fem_jax import reduced as rd
    dev = dv.load(device)
    p0 = fj.scale_loads(params, 0.0)  # the material, unloaded
    spec = dv.device_spec(model, dev, p0, pads=dev.pad_names if dev.contact == "all" else None)
    t = time.perf_counter()
    rm = rd.build_reduced(model, spec, p0, **dv.reduced_training(dev), progress=False)
    train_s = time.perf_counter() - t
    res = rd.reduced_equilibrium(rm, params)  # warm-up compile
    ms = _median_ms(lambda: rd.reduced_equilibrium(rm, params).u, max(repeats, 30))
    tip_full = _tip_displacement(model, fj.full_displacement(model, u_full))
    tip_red = _tip_displacement(model, fj.full_displacement(model, rm.V @ res.u))
    return dict(reduced_forward_ms=round(ms, 3), reduced_newton_iters=int(res.iterations),
                reduced_converged=bool(res.converged), reduced_modes=rm.static.n_modes,
                reduced_quadrature_points=rm.static.n_points, reduced_train_s=round(train_s, 1),
                reduced_tip_err_pct=round(100 * float(jnp.linalg.norm(tip_red - tip_full) / jnp.linalg.norm(tip_full)), 4))


def _accuracy(device: str, model, params, max_dofs: int) -> dict:
    """The nominal tip deflection on the default mesh and its nested refinements (k = 2 and,
    when model's DOFs x 27 stay under max_dofs, 3): the default mesh's distance to the finest,
    and the Richardson extrapolation when three meshes converged monotonically."""
    deflections, dofs = [], []
    for k in (1, 2, 3):
        if k == 3 and 27 * int(model.static.n_free) > max_dofs:
            break
        m = model if k == 1 else _refined(device, k)
        d, r = _tip_deflection(m, params if k == 1 else dv.nominal_params(m, dv.load(device)))
        print(f"  {device}: cells split {k}^3: {m.static.n_free} DOFs, tip {1e3 * d:.4f} mm, "
              f"converged {bool(r.converged)}", file=sys.stderr, flush=True)
        deflections.append(d if bool(r.converged) else np.nan)
        dofs.append(int(m.static.n_free))
    d0, finest = deflections[0], deflections[-1]
    num = lambda x, digits: round(float(x), digits) if np.isfinite(x) else None  # JSON has no NaN: an unconverged mesh
    out = dict(reference_dofs=dofs[-1], tip_deflection_mm=num(1e3 * d0, 4),
               refined_dofs=dofs[1:], refined_tip_deflection_mm=[num(1e3 * d, 4) for d in deflections[1:]],
               discretization_err_pct=num(100 * (d0 - finest) / finest, 3),
               discretization_reference=f"the finest nested refinement ({dofs[-1]} DOFs, {dofs[-1] / dofs[0]:.1f}x)")
    extrapolated, order = richardson(deflections) if len(deflections) == 3 else (None, None)
    out.update(convergence_order=None if order is None else round(order, 2),
               extrapolated_tip_deflection_mm=None if extrapolated is None else round(1e3 * extrapolated, 4),
               err_vs_extrapolated_pct=None if extrapolated is None else round(100 * (d0 - extrapolated) / extrapolated, 3))
    return out


def bench(device: str, repeats: int, reference: bool, jaxfem: bool, reduced: bool,
          max_reference_dofs: int = 400_000) -> dict:
    model = dv.device_model(dv.load(device))
    params = dv.nominal_params(model, dv.load(device))
    solve = lambda p: fj.equilibrium(model, p)
    res = solve(params)  # warm-up compile
    forward_ms = _median_ms(lambda: solve(params).u, repeats)

    def tip_sum(p):
        _, U = fj.solve_full(model, p)
        return jnp.sum(fj.effector_positions(model, U, "tip"))

    grad = jax.jit(jax.grad(tip_sum))
    jax.block_until_ready(grad(params))
    grad_ms = _median_ms(lambda: grad(params), repeats)
    row = dict(device=device, dofs=int(model.static.n_free), element=model.static.mesh.element,
               forward_ms=round(forward_ms, 2), forward_grad_ms=round(grad_ms, 2),
               newton_iters=int(res.iterations), converged=bool(res.converged),
               rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1))
    if reference:
        row.update(_accuracy(device, model, params=params, max_dofs=max_reference_dofs))
    if reduced:
        row.update(_reduced_forward(device, model, params, res.u, repeats))
    # experiments/jaxfem solves a clamped box under an end-face traction: the strip's case
    box = np.isclose(float(jnp.sum(model.nodal_volume)), np.prod(np.ptp(np.asarray(model.nodes), axis=0)), rtol=1e-9)
    if box and not model.chamber.shape[0]:
        ms, why = _jaxfem(model, params) if jaxfem else (None, "skipped (--skip-jaxfem)")
        row["jaxfem_forward_ms"] = ms
        if why:
            row["jaxfem_note"] = why
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)  # this machine varies: a median of 15
    ap.add_argument("--devices", nargs="+", default=["strip", "finger", "finger_bellows"],
                    help="shipped ids or device files (.toml)")
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--max-reference-dofs", type=int, default=400_000,
                    help="the 3^3 refinement is solved only below this many DOFs (memory: ~20 kB a DOF)")
    ap.add_argument("--skip-jaxfem", action="store_true")
    ap.add_argument("--skip-reduced", action="store_true", help="skip training the reduced model")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_fem.json")
    a = ap.parse_args(argv)
    rows = json.loads(a.out.read_text()) if a.out.exists() else {}
    for device in a.devices:
        row = bench(device, a.repeats, not a.skip_reference, not a.skip_jaxfem, not a.skip_reduced,
                    a.max_reference_dofs)
        print(json.dumps(row), flush=True)
        rows[dv.load(device).id] = row
        write_json(a.out, rows)


if __name__ == "__main__":
    sys.exit(main())
