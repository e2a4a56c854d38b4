"""Design study of the bellows finger (fem_jax.parametric.BellowsFingerGeometry, issue 15).

    python -m experiments.finger_design                    # all three tables
    python -m experiments.finger_design --only design      # or stability, or convergence
    python -m experiments.finger_design --only convergence --cases "5 N at x80mm"
    python -m experiments.finger_design --order A.json B.json   # order from two nested families

What it measures (results/finger_design/finger_design[_ONLY].json, .md, and a .png of the pushes):

- **Design table**, on the reference mesh: pushes of 0-5 N at each contact point at zero and at
  full pressure, each a load path in 1 N steps (warm-started): converged or not, the tip
  deflection (displacement from rest), the smallest bellows gap (the model has no
  self-contact, so a gap must stay open) and the layer's length error; the path goes on past
  5 N up to --search-to to find where it first fails (Newton stops, or a gap closes). Then the
  pressure sweep: tip motion at DESIGN.md's 1.8 kPa and at 1.8 kPa x the design's pressure
  scale, against 20x the tracker's 0.025 mm.
- **Stability**, on the device file's mesh: the tangent's lowest eigenvalue at 5 N on each
  contact point, with and without pressure, against the unloaded body's (no bifurcation on
  the way while it stays positive and near it).
- **Convergence table**: the device file's mesh (the estimator's), optionally a middle one, and
  the reference (its grid refined --refine times in every direction, from --reference-cell),
  at the protocols' load cases (pressure alone; each contact point at 5 N without and with
  nominal pressure; the nominal load): the tip deflection's error against the reference, and
  the contact force error for a given shape -- the estimator on the coarse mesh fed the
  reference's readout at the known pressure. With a middle mesh it prints an order from the
  three meshes (meaningful only if they are nested); --order takes two convergence results,
  each a mesh and its own refinement, and finds the order at which both extrapolate alike.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fem_jax as fj  # noqa: E402
from fem_jax import devices as dv  # noqa: E402
from fem_jax import parametric as pm  # noqa: E402
from fem_jax.estimator import readout  # noqa: E402
from fem_jax.files import atomic_write, write_json  # noqa: E402

TRACKER_NOISE = 0.025e-3  # [m] the tracker's marker noise (calibration/tracker.py, README)
USABLE_SWEEP = 20 * TRACKER_NOISE  # [m] smallest tip motion a pressure sweep must give
PAPER_PRESSURE = 1.8e3  # [Pa] DESIGN.md's nominal finger pressure


# ---------------------------------------------------------------- measurements


def tip_deflection(model, U) -> np.ndarray:
    """(3,) displacement from rest of the device's tip point [m]."""
    return np.asarray(fj.effector_positions(model, U, "tip")[0] - fj.effector_positions(model, jnp.zeros_like(U), "tip")[0])


def bellows_gaps(model, U, g: pm.BellowsFingerGeometry) -> np.ndarray:
    """(n_chambers - 1,) smallest deformed width [m] of each gap between chambers.

    Each gap is bounded by two facing walls (x = lo and x = hi above the spine). For every
    pair of facing nodes (same y, z at rest) the width is their separation along the gap's
    axis, the deformed direction across the gap's floor (the spine's surface, which bends but
    is never crushed, so the axis keeps its sense when walls cross); a negative width means
    the walls pass through each other, which the model (no self-contact) would not stop."""
    X = np.asarray(model.static.mesh.nodes)
    x = X + np.asarray(U)
    out = []
    for lo, hi in g.gaps():
        sides = []
        for at in (lo, hi):
            idx = np.flatnonzero((np.abs(X[:, 0] - at) < 1e-7) & (X[:, 2] > g.spine - 1e-7))
            sides.append({(round(X[i, 1], 7), round(X[i, 2], 7)): i for i in idx})
        keys = sorted(set(sides[0]) & set(sides[1]))
        floor = [k for k in keys if abs(k[1] - g.spine) < 1e-7]
        if not floor or len(floor) == len(keys):
            raise ValueError(f"no facing wall nodes across the gap at x = {lo * 1e3:g}-{hi * 1e3:g} mm")
        pair = lambda ks: x[[sides[1][k] for k in ks]] - x[[sides[0][k] for k in ks]]
        axis = pair(floor).mean(axis=0)
        out.append(float(np.min(pair(keys) @ (axis / np.linalg.norm(axis)))))
    return np.array(out)


def solve(model, dev, pressure: float, pad: str | None, force: float, u0=None):
    forces = np.zeros(len(model.static.pad_names))
    if pad is not None:
        forces[model.static.pad_names.index(pad)] = force
    params = dv.device_params(model, dev, pressure=pressure, forces=forces)
    res = fj.equilibrium(model, params, u0)
    return params, res, fj.full_displacement(model, res.u)


def lowest_eigenvalue(model, u, params) -> float:
    """Smallest eigenvalue [N/m] of the tangent K(u) on the free DOFs (shift-invert Lanczos
    about 0): positive on a stable equilibrium path; it falls through zero where the path
    bifurcates or reaches a limit point, which a Newton solve can step over unnoticed."""
    import scipy.sparse.linalg as spla

    from fem_jax.linsolve import csc_matrix

    K = csc_matrix(model.static, np.asarray(fj.tangent_values(model, u, params)))
    return float(spla.eigsh(K, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0])


def stability_table(model, dev, force: float = 5.0, progress=print) -> list[dict]:
    """The tangent's lowest eigenvalue at rest, at full pressure and at `force` on each contact
    point at zero and full pressure (one mesh; a load path from rest to each)."""
    rows = []
    for pressure in (0.0, dev.pressure_range[1]):
        for pad in (None, *dev.contact_pads):
            if pad is None and pressure == 0.0:
                params, res, _ = solve(model, dev, 0.0, None, 0.0)
            else:
                params, res, _ = solve(model, dev, pressure, pad, force if pad else 0.0)
            lam = lowest_eigenvalue(model, res.u, params) if bool(res.converged) else math.nan
            rows.append(dict(pressure_Pa=pressure, pad=pad, force_N=force if pad else 0.0,
                             converged=bool(res.converged), lowest_eigenvalue_N_per_m=lam))
            progress(f"  stability p={pressure:.0f} Pa {pad or 'no contact'}: lowest eigenvalue {lam:.4g} N/m")
    for r in rows:  # against the unloaded body's (its softest mode: bending across the width)
        r["relative_to_rest"] = r["lowest_eigenvalue_N_per_m"] / rows[0]["lowest_eigenvalue_N_per_m"]
    return rows


def force_for_shape(model, dev, params, target, pressure: float, pad: str) -> tuple[float, str]:
    """The estimator's contact force at pad [N] on model for readout target, pressure known."""
    spec = dv.device_spec(model, dev, params, pads=(pad,))
    known = (pressure,) if dev.has_pressure else ()
    est = fj.estimate(model, spec, params, np.asarray(target), known)
    j = spec.actuators.index(pad)
    return float(est.lam[j]), fj.Status(int(est.status)).name


# ---------------------------------------------------------------- the two tables


def design_table(model, dev, g, search_to: float, progress=print) -> dict:
    """Load paths at each contact point at zero and full pressure, and the pressure sweep."""
    p_full = dev.pressure_range[1]
    paths = []
    for pressure in (0.0, p_full):
        _, res0, U0 = solve(model, dev, pressure, None, 0.0)
        for pad in dev.contact_pads:
            rows, u, failed_at = [], res0.u, None
            for f in np.arange(0.0, search_to + 0.5, 1.0):
                _, res, U = (None, res0, U0) if f == 0 else solve(model, dev, pressure, pad, float(f), u)
                ok = bool(res.converged)
                gap = bellows_gaps(model, U, g).min() if ok else math.nan
                tip = tip_deflection(model, U) if ok else np.full(3, math.nan)
                rows.append(dict(force_N=float(f), converged=ok, newton_iters=int(res.iterations),
                                 tip_deflection_mm=round(1e3 * float(np.linalg.norm(tip)), 3),
                                 tip_mm=np.round(1e3 * tip, 3).tolist(), min_gap_mm=round(1e3 * gap, 3),
                                 layer_length_error_pct=round(100 * float(fj.constraint_length_error(model, U)), 4)))
                if not ok or gap <= 0:
                    failed_at = dict(force_N=float(f), why="Newton did not converge" if not ok else "a bellows gap closed")
                    break
                u = res.u
            upto5 = [r for r in rows if r["force_N"] <= 5.0]
            paths.append(dict(pressure_Pa=pressure, pad=pad, rows=rows, fails_at=failed_at,
                              ok_to_5N=len(upto5) == 6 and all(r["converged"] and r["min_gap_mm"] > 0 for r in upto5)))
            progress(f"  path p={pressure:.0f} Pa {pad}: 5 N tip {upto5[-1]['tip_deflection_mm'] if upto5 else 'n/a'} mm, "
                     f"min gap {min(r['min_gap_mm'] for r in upto5) if upto5 else 'n/a'} mm, first failure "
                     f"{failed_at or f'none up to {search_to:g} N'}")
    sweep = []
    for pressure in (PAPER_PRESSURE, PAPER_PRESSURE * g.pressure_scale, p_full):
        _, res, U = solve(model, dev, pressure, None, 0.0)
        sweep.append(dict(pressure_Pa=pressure, converged=bool(res.converged),
                          tip_deflection_mm=round(1e3 * float(np.linalg.norm(tip_deflection(model, U))), 4),
                          min_gap_mm=round(1e3 * float(bellows_gaps(model, U, g).min()), 3)))
    paper = sweep[0]["tip_deflection_mm"] * 1e-3
    return dict(paths=paths, pressure_sweep=sweep, usable_sweep_mm=1e3 * USABLE_SWEEP,
                smallest_usable_scale=math.ceil(USABLE_SWEEP / paper) if paper > 0 else None)


def load_cases(dev) -> list[tuple[str, float, str | None, float]]:
    """(label, pressure [Pa], pad, force [N]): pressure alone, each point at 5 N without and with
    the nominal pressure, and the nominal load (the device file's)."""
    p = dev.nominal["pressure"]
    cases = [("pressure alone", p, None, 0.0)]
    for pad in dev.contact_pads:
        cases += [(f"5 N at {pad}", 0.0, pad, 5.0), (f"{p / 1e3:g} kPa + 5 N at {pad}", p, pad, 5.0)]
    pad, f = max(dev.nominal["forces"].items(), key=lambda kv: abs(kv[1]))
    if (pad, f) != (pad, 5.0):  # otherwise already a row
        cases.append(("nominal", p, pad, f))
    return cases


def observed_order(h, q) -> float | None:
    """Order p of q(h) = q* + C h^p from three meshes (h decreasing, any ratios), or None when
    the differences do not shrink monotonically (no asymptotic range)."""
    h, q = np.asarray(h, float), np.asarray(q, float)
    d1, d2 = q[0] - q[1], q[1] - q[2]
    if d1 == 0 or d2 == 0 or np.sign(d1) != np.sign(d2) or abs(d2) >= abs(d1):
        return None
    f = lambda p: (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - d1 / d2
    lo, hi = 0.05, 8.0
    if f(lo) * f(hi) > 0:
        return None
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def order_from_families(a: tuple[float, float], b: tuple[float, float], ratio: float = 2.0):
    """(order p, extrapolated q*) from two nested families, each a (coarse, fine) pair refined
    by `ratio`: the p at which both families' Richardson extrapolations
    q* = fine + (fine - coarse) / (ratio^p - 1) agree; None when no p in (0.05, 8) makes them."""
    (a0, a1), (b0, b1) = a, b
    gap = lambda p: (a1 + (a1 - a0) / (ratio ** p - 1)) - (b1 + (b1 - b0) / (ratio ** p - 1))
    lo, hi = 0.05, 8.0
    if not gap(lo) * gap(hi) < 0:  # no sign change (identical families agree at every p)
        return None
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(lo) * gap(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    return p, b1 + (b1 - b0) / (ratio ** p - 1)


def families_report(paths: list[Path]) -> str:
    """The order and extrapolated tip deflection per load case shared by two convergence results,
    each of a mesh and its own refinement (the first and last meshes of each are used)."""
    fams = []
    for path in paths:
        c = json.loads(Path(path).read_text())["convergence"]
        first, last = list(c["dofs"])[0], c["reference"]
        fams.append({r["case"]: (r["meshes"][first]["tip_deflection_mm"], r["meshes"][last]["tip_deflection_mm"])
                     for r in c["rows"]})
    lines = ["| case | order | extrapolated tip [mm] | errors of the four meshes vs it |", "|---|---|---|---|"]
    for case in fams[0]:
        if case not in fams[1]:
            continue
        got = order_from_families(fams[0][case], fams[1][case])
        if got is None:
            lines.append(f"| {case} | not resolved | — | — |")
            continue
        p, q = got
        errs = " / ".join(f"{100 * (v - q) / q:+.1f} %" for v in sorted([*fams[0][case], *fams[1][case]]))
        lines.append(f"| {case} | {p:.2f} | {q:.3f} | {errs} |")
    return "\n".join(lines) + "\n"


def convergence_table(dev, meshes: dict, cases=None, progress=print) -> dict:
    """meshes: label -> mesh options of device_model, coarsest first, the reference last;
    cases: labels of load_cases to run (default all)."""
    models, solves = {}, {}
    for label, opts in meshes.items():
        t = time.time()
        models[label] = dv.device_model(dev, **opts)
        progress(f"  mesh {label}: {models[label].static.n_free:,} DOFs ({time.time() - t:.0f} s to build)")
    ref = list(meshes)[-1]
    rows = []
    for case, pressure, pad, force in load_cases(dev):
        if cases and case not in cases:
            continue
        row = dict(case=case, meshes={})
        for label, model in models.items():
            t = time.time()
            params, res, U = solve(model, dev, pressure, pad, force)
            solves[label] = (params, res, U)
            row["meshes"][label] = dict(converged=bool(res.converged), seconds=round(time.time() - t, 1),
                                        tip_deflection_mm=1e3 * float(np.linalg.norm(tip_deflection(model, U))))
        q_ref = row["meshes"][ref]["tip_deflection_mm"]
        ref_model, (ref_params, _, ref_U) = models[ref], solves[ref]
        if pad is not None:  # the reference's shape, read as the estimator reads it (same physical points)
            target = readout(ref_model, dv.device_spec(ref_model, dev, ref_params, pads=(pad,)), ref_U)
        for label, model in models.items():
            m = row["meshes"][label]
            m["tip_error_pct"] = 100 * (m["tip_deflection_mm"] - q_ref) / q_ref
            if pad is not None and label != ref:
                f_est, status = force_for_shape(model, dev, solves[label][0], target, pressure, pad)
                m.update(force_for_shape_N=f_est, force_error_pct=100 * (f_est - force) / force, estimate_status=status)
        rows.append(row)
        progress(f"  {case}: " + ", ".join(
            f"{k} {v['tip_deflection_mm']:.3f} mm ({v['tip_error_pct']:+.2f} %"
            + (f", force {v['force_error_pct']:+.2f} %" if "force_error_pct" in v else "") + ")"
            for k, v in row["meshes"].items()))
    dofs = {k: int(m.static.n_free) for k, m in models.items()}
    out = dict(dofs=dofs, reference=ref, rows=rows)
    if len(models) >= 3:
        h = [dofs[k] ** (-1 / 3) for k in models]
        out["order"] = {r["case"]: observed_order(h[-3:], [r["meshes"][k]["tip_deflection_mm"] for k in list(models)[-3:]])
                        for r in rows}
    return out


# ---------------------------------------------------------------- report


def markdown(result: dict) -> str:
    lines = []
    if "design" in result:
        d = result["design"]
        lines += ["## Design table (reference mesh)", "",
                  "| pressure [kPa] | pad | tip at 5 N [mm] | min gap 0-5 N [mm] | Newton converged 0-5 N | first failure |",
                  "|---|---|---|---|---|---|"]
        for p in d["paths"]:
            upto5 = [r for r in p["rows"] if r["force_N"] <= 5]
            fail = p["fails_at"]
            failure = f"{fail['force_N']:g} N ({fail['why']})" if fail else "none in the search"
            lines.append(f"| {p['pressure_Pa'] / 1e3:g} | {p['pad']} | {upto5[-1]['tip_deflection_mm']:.2f} | "
                         f"{min(r['min_gap_mm'] for r in upto5):.2f} | {'yes' if p['ok_to_5N'] else 'NO'} | "
                         f"{failure} |")
        lines += ["", "| pressure [kPa] | tip motion [mm] | min gap [mm] |", "|---|---|---|"]
        lines += [f"| {s['pressure_Pa'] / 1e3:g} | {s['tip_deflection_mm']:.3f} | {s['min_gap_mm']:.2f} |"
                  for s in d["pressure_sweep"]]
        lines += ["", f"Usable sweep: >= {d['usable_sweep_mm']:.2f} mm; smallest pressure scale giving it at 1.8 kPa: "
                      f"{d['smallest_usable_scale']}", ""]
    if "stability" in result:
        lines += ["## Stability: the tangent's lowest eigenvalue (the device file's mesh)", "",
                  "| pressure [kPa] | load | converged | lowest eigenvalue [N/m] | relative to rest |", "|---|---|---|---|---|"]
        for r in result["stability"]:
            load = f"{r['force_N']:g} N at {r['pad']}" if r["pad"] else "none"
            lines.append(f"| {r['pressure_Pa'] / 1e3:g} | {load} | {'yes' if r['converged'] else 'NO'} | "
                         f"{r['lowest_eigenvalue_N_per_m']:.4g} | {r['relative_to_rest']:.3f} |")
        lines += [""]
    if "convergence" in result:
        c = result["convergence"]
        labels = list(c["dofs"])
        lines += ["## Convergence (tip deflection error and force-for-shape error against the reference)", "",
                  "| case | " + " | ".join(f"{k} ({c['dofs'][k]:,} DOFs)" for k in labels) + " |",
                  "|---|" + "---|" * len(labels)]
        for r in c["rows"]:
            cells = []
            for k in labels:
                m = r["meshes"][k]
                cell = f"{m['tip_deflection_mm']:.3f} mm"
                if k != c["reference"]:
                    cell += f" ({m['tip_error_pct']:+.2f} %" + (f"; force {m['force_error_pct']:+.2f} %" if "force_error_pct" in m else "") + ")"
                cells.append(cell)
            lines.append(f"| {r['case']} | " + " | ".join(cells) + " |")
        if "order" in c:
            lines += ["", "Observed order (tip deflection, three finest meshes): " + ", ".join(
                f"{k}: {'n/a' if v is None else f'{v:.2f}'}" for k, v in c["order"].items())]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = result["design"]["paths"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for p in paths:
        rows = [r for r in p["rows"] if r["converged"]]
        if rows[0]["force_N"] > 0:  # a result written before the 0 N row was kept: the pressure alone's
            alone = [s for s in result["design"]["pressure_sweep"] if s["pressure_Pa"] == p["pressure_Pa"]]
            rows = [dict(force_N=0.0, tip_deflection_mm=alone[0]["tip_deflection_mm"] if alone else 0.0,
                         min_gap_mm=alone[0]["min_gap_mm"] if alone else math.nan)] + rows
        style = "-" if p["pressure_Pa"] == 0 else "--"
        lab = f"{p['pad']}, {p['pressure_Pa'] / 1e3:g} kPa"
        a.plot([r["force_N"] for r in rows], [r["tip_deflection_mm"] for r in rows], style, marker="o", ms=3, label=lab)
        b.plot([r["force_N"] for r in rows], [r["min_gap_mm"] for r in rows], style, marker="o", ms=3, label=lab)
    a.axvline(5, color="k", lw=0.6)
    b.axvline(5, color="k", lw=0.6)
    b.axhline(0, color="r", lw=0.8)
    a.set(xlabel="contact force [N]", ylabel="tip deflection [mm]", title="pushes along +z (reference mesh)")
    b.set(xlabel="contact force [N]", ylabel="smallest bellows gap [mm]", title="gaps must stay open (no self-contact)")
    a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="finger_bellows", help="a bellows finger device (default: the shipped one)")
    ap.add_argument("--out", type=Path, default=Path("results/finger_design"))
    ap.add_argument("--only", choices=("design", "convergence", "stability"))
    ap.add_argument("--refine", type=int, default=2, help="reference mesh: the grid's cells split this many times")
    ap.add_argument("--reference-cell", type=float, default=None,
                    help="reference mesh: largest cell [m] before refining (default: the device file's)")
    ap.add_argument("--middle-cell", type=float, default=None, help="a middle mesh's largest cell [m] (for the order)")
    ap.add_argument("--search-to", type=float, default=10.0, help="largest push [N] of the failure search")
    ap.add_argument("--cases", nargs="*", help="convergence: only these load cases (labels as printed)")
    ap.add_argument("--order", nargs=2, type=Path, metavar="JSON",
                    help="print the order from two convergence results of nested families, then stop")
    args = ap.parse_args(argv)
    if args.order:
        print(families_report(args.order))
        return 0
    dev = dv.load(args.device)
    g = pm.BellowsFingerGeometry()
    if dev.path.resolve() != (pm.SHIPPED_DIR / "finger_bellows.toml").resolve():
        print(f"{dev.path}: gaps are measured on parametric.BellowsFingerGeometry()'s defaults", file=sys.stderr)
    ref_opts = dict(refine=args.refine, **({} if args.reference_cell is None else dict(max_cell=(args.reference_cell,) * 3)))
    meshes = {"estimator": {}}
    if args.middle_cell is not None:
        meshes["middle"] = dict(max_cell=(args.middle_cell,) * 3)
    meshes["reference"] = ref_opts
    args.out.mkdir(parents=True, exist_ok=True)
    result = dict(device=str(dev.path), geometry={k: getattr(g, k) for k in g.__dataclass_fields__}, meshes=meshes)
    t0 = time.time()
    if args.only in (None, "convergence"):
        print("convergence table", flush=True)
        result["convergence"] = convergence_table(dev, meshes, args.cases)
    if args.only in (None, "stability"):
        print("stability (the device file's mesh)", flush=True)
        result["stability"] = stability_table(dv.device_model(dev), dev)
    if args.only in (None, "design"):
        print("design table (reference mesh)", flush=True)
        result["design"] = design_table(dv.device_model(dev, **ref_opts), dev, g, args.search_to)
        plot(result, args.out / "finger_design.png")
    result["wall_s"] = round(time.time() - t0, 1)
    name = "finger_design" if args.only is None else f"finger_design_{args.only}"
    write_json(args.out / f"{name}.json", result)
    text = markdown(result)
    atomic_write(args.out / f"{name}.md", text.encode())
    print(text)
    print(f"wrote {args.out}/{name}.json, .md{', .png' if 'design' in result else ''} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
