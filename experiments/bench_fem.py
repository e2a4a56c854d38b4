"""Benchmark of the forward solve and its implicit gradient on both devices.

    python -m experiments.bench_fem [--repeats 5] [--skip-reference] [--skip-jaxfem]

Prints one JSON object per device: dofs, element, forward_ms (median Newton solve to
convergence from the undeformed state at the nominal load, after a warm-up compile),
forward_grad_ms (forward plus the gradient of the tip position w.r.t. E, nu and the loads),
newton_iters, rss_mb, discretization_err_pct (tip deflection against a mesh refined 2x
along every axis, i.e. about 8x the DOFs) and, on the strip row, jaxfem_forward_ms (same
mesh, Neo-Hookean material and load in jax-fem, run in its own environment made by
experiments/jaxfem/setup_env.sh; null with a reason when that environment is absent).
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

ROOT = Path(__file__).resolve().parent.parent
DEVICES = {
    "strip": dict(build=dv.strip_model, max_cell=(0.010, 0.005, 0.002)),
    "finger": dict(build=dv.finger_model, max_cell=(0.009, 0.014, 0.013)),
}


def _tip_deflection(model, params):
    res, U = fj.solve_full(model, params)
    tip = fj.effector_positions(model, U, "tip") - fj.effector_positions(model, jnp.zeros_like(U), "tip")
    return float(jnp.linalg.norm(tip)), res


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
    g = dv.StripGeometry()
    with tempfile.TemporaryDirectory() as d:
        npz = Path(d) / "mesh.npz"
        force = float(params.forces[-1])
        np.savez(npz, nodes=mesh.nodes, cells=mesh.cells, clamped=mesh.node_sets["clamped"],
                 load_face_x=g.length, traction=np.array([0.0, 0.0, -force / (g.width * g.thickness)]),
                 E=float(params.E), nu=float(params.nu))
        out = subprocess.run([str(py), str(ROOT / "experiments" / "jaxfem" / "solve_npz.py"), str(npz)],
                             capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        return None, "jax-fem run failed: " + out.stderr.strip().splitlines()[-1][:200]
    row = json.loads(out.stdout.strip().splitlines()[-1])
    return row.get("forward_ms"), None


def bench(device: str, repeats: int, reference: bool, jaxfem: bool) -> dict:
    spec = DEVICES[device]
    model = spec["build"](max_cell=spec["max_cell"])
    params = dv.nominal_params(model, device)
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
        fine = spec["build"](max_cell=tuple(0.5 * c for c in spec["max_cell"]))
        d_coarse, r1 = _tip_deflection(model, params)
        d_fine, r2 = _tip_deflection(fine, dv.nominal_params(fine, device))
        ok = bool(r1.converged) and bool(r2.converged)
        row.update(reference_dofs=int(fine.static.n_free),
                   discretization_err_pct=round(100 * abs(d_coarse - d_fine) / d_fine, 3) if ok else None,
                   tip_deflection_mm=round(1e3 * d_coarse, 3), reference_tip_deflection_mm=round(1e3 * d_fine, 3))
    if device == "strip":
        ms, why = _jaxfem(model, params) if jaxfem else (None, "skipped (--skip-jaxfem)")
        row["jaxfem_forward_ms"] = ms
        if why:
            row["jaxfem_note"] = why
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--devices", nargs="+", default=list(DEVICES))
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--skip-jaxfem", action="store_true")
    a = ap.parse_args(argv)
    for device in a.devices:
        print(json.dumps(bench(device, a.repeats, not a.skip_reference, not a.skip_jaxfem)), flush=True)


if __name__ == "__main__":
    sys.exit(main())
