"""Sim-to-real gap diagnosis of one dataset: where the calibrated model disagrees with the
recordings, which candidate effect explains it, and how far the held-out gap shrinks.

    python -m experiments.diagnose --dataset datasets/strip_sensor_hysteresis --out results/diagnosis

Reads only what the dataset loader gives (never a truth file), so it runs on a recording of a real
rig. It calibrates the dataset itself (the staged calibration of calibration.identify: regressor on
the training session; finger E from the sweeps and the scale on the validation forces) or takes
the calibration a previous run saved (`--calibration DIR/calibration.npz`), trains the reduced
chain (cached per rig under --cache: it serves every E and scale), and runs
calibration.diagnosis with the validation session as the fit split and the test session held
out. Writes (atomically) DIR/diagnosis.json, DIR/report.md, DIR/calibration.npz and plots
DIR/diagnosis_*.png.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np


def calibrate(est, data, key, out: Path, calibration: Path | None, red=None):
    """(regressor params, ModelParams, info): from `calibration` (a saved calibration.npz) or the
    staged calibration of the dataset (on the reduced chain red, if given), saved to
    out/calibration.npz."""
    from calibration import identify as idf

    if calibration is not None:
        reg, mp, _ = idf.load_calibration(calibration, data.device)
        return reg, mp, {"calibration": str(calibration)}
    reg, mp, info = idf.staged_calibration(est, data, key, red=red)
    idf.save_calibration(out / "calibration.npz", data.device, reg, mp)
    return reg, mp, info


def plots(out: Path, ctx, base, final, result):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from calibration import diagnosis as dg

    s = ctx.sessions["test"]
    t = np.asarray(s.t)[s.rows]
    K = s.markers.shape[1]
    mask = base.ok & final.ok
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    ax = axes[0, 0]
    for ev, label in ((base, "base"), (final, "with " + (", ".join(result["selected"]) or "no effect"))):
        rms = np.sqrt(np.mean(ev.r[mask][:, :2 * K].reshape(-1, K, 2) ** 2, axis=(0, 2)))
        ax.plot(np.arange(1, K + 1), rms, "o-", label=label)
    ax.set_xlabel("marker (from the base)")
    ax.set_ylabel("weighted residual RMS [-]")
    ax.set_title("held-out residual along the body")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    defl = dg._deflection(s, s.rows)
    rate = np.gradient(defl, t)
    tip = base.r[:, 2 * K - 1]
    ax.scatter(1e3 * defl[mask & (rate > 0)], tip[mask & (rate > 0)], s=4, label="loading")
    ax.scatter(1e3 * defl[mask & (rate <= 0)], tip[mask & (rate <= 0)], s=4, label="unloading")
    ax.set_xlabel("deflection [mm]")
    ax.set_ylabel("tip z residual (base, weighted)")
    ax.set_title("loading vs unloading")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    e = np.sqrt(np.mean(base.r ** 2, axis=1))
    ax.plot(t[mask], e[mask], ".", ms=3, label="vs time")
    ax2 = ax.twiny()
    ax2.plot(1e3 * np.abs(rate[mask]), e[mask], "r.", ms=2, alpha=0.4)
    ax.set_xlabel("time [s]")
    ax2.set_xlabel("|deflection rate| [mm/s] (red)")
    ax.set_ylabel("frame residual RMS (base)")
    ax = axes[1, 1]
    rk = result["ranking"]
    y = np.arange(len(rk))
    ax.barh(y, [-np.log10(max(f["p_value"], 1e-4)) for f in rk],
            color=["C2" if f["verdict"] == "present" else "C7" if f["verdict"] == "absent" else "C1" for f in rk])
    ax.axvline(-np.log10(result["screen_level"]), color="k", ls="--", lw=1)
    ax.set_yticks(y, [f"{f['effect']} ({f['verdict']})" for f in rk], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("-log10 p (score test); dashed: the screen's level")
    ax.set_title("ranking")
    fig.tight_layout()
    fig.savefig(out / "diagnosis.png", dpi=110)
    plt.close(fig)


def report_md(result, where_base, meta) -> str:
    lines = [f"# Diagnosis of {meta['dataset']}", "",
             f"rig {meta['rig']}; fit split `val` ({result['frames']['fit']} frames), held out `test` "
             f"({result['frames']['held_out']} frames); wall {meta['wall_s']:.0f} s.", "",
             f"Held-out gap (weighted mean square): {result['gap_base']:.4g} -> {result['gap_final']:.4g} "
             f"({100 * (1 - result['gap_final'] / result['gap_base']):.1f} % less) with "
             f"{', '.join(result['selected']) or 'no effect named'}; mean marker error "
             f"{meta['marker_err_mm_base']:.3f} -> {meta['marker_err_mm_final']:.3f} mm.", "",
             *([f"**Coverage.** {meta['coverage_note']}", ""] if meta.get("coverage_note") else []),
             *[f"Held-out gap on the {k} path: {v['gap_base']:.4g} -> {v['gap_final']:.4g}." for k, v in
               result["paths"].items() if k != "chain"], "",
             "| effect | path | verdict | p (score test) | held-out gap reduction | parameters (95 % interval) |",
             "|---|---|---|---|---|---|"]
    for f in result["ranking"]:
        params = "; ".join(f"{k} {v['value']:.4g} [{v['ci95'][0]:.3g}, {v['ci95'][1]:.3g}] {v['unit']}"
                           for k, v in list(f["params"].items())[:4])
        if len(f["params"]) > 4:
            params += f"; ... ({len(f['params'])} parameters)"
        red = "" if f["gap_reduction_pct"] is None else f"{f['gap_reduction_pct']:.1f} %"
        lines.append(f"| {f['effect']} | {f['path']} | {f['verdict']} | {f['p_value']:.3g} | {red} | {params} |")
    lines += ["", f"Not modelled yet (never reported absent): {', '.join(result['untested'])}.", "",
              "## Where (held-out, base model): share of the gap [90 % block-bootstrap interval] / share of frames", ""]
    for dim, groups in where_base.items():
        if dim in ("body", "path", "force_share"):
            continue
        cells = ", ".join(f"{g} {v['share']:.2f} [{v['ci90'][0]:.2f}, {v['ci90'][1]:.2f}] / {v['frames']:.2f}"
                          for g, v in groups.items())
        lines.append(f"- {dim}: {cells}")
    body = ", ".join(f"{v['share']:.2f}" for v in where_base["body"])
    lines.append(f"- along the body (markers base -> tip): {body}")
    if "path" in where_base:
        lines.append(f"- mechanics alone (camera shape as target) / whole chain: {where_base['path']['mechanics_over_total']:.2f}")
    return "\n".join(lines) + "\n"


def context(dataset: Path, out: Path, seed: int = 0, calibration: Path | None = None, cache: Path | None = None,
            device: Path | None = None, say=lambda m: None, discretisation: bool = True):
    """(calibration.diagnosis Context, RigData, calibrated ModelParams, calibration info) of one
    dataset: its recordings loaded, the reduced chain (cached under cache, default out), the
    calibration (given, or made and saved to out/calibration.npz), and (discretisation, where
    `calibration.diagnosis.refined_estimator` allows) the refined mesh's reduced chain."""
    from calibration import chain as ch
    from calibration import diagnosis as dg
    from calibration import identify as idf
    from fem_jax import devices as dv

    out.mkdir(parents=True, exist_ok=True)
    data = idf.prepare(dataset, dv.load(device) if device else None)
    est = ch.make_estimator(data.device)
    say(f"{dataset}: {data.rig}, sessions {sorted(data.frames)}; calibrating")
    say("reduced chain")
    # at the device file's material (it serves every E and scale), kept under its fingerprint
    red = ch.reduced_chain(est, ch.model_params(data.device.material.E), progress=True, cache=cache or out)
    reg, mp, info = calibrate(est, data, jax.random.PRNGKey(seed), out, calibration,
                              red if ch.chain_engine(est) == "reduced" else None)
    alts = {}
    fine = dg.refined_estimator(est) if discretisation else None
    if fine is not None:
        say(f"reduced chain of the refined mesh ({fine.model.static.n_free} DOFs: the discretisation candidate)")
        alts["discretisation"] = (fine, ch.reduced_chain(fine, ch.model_params(data.device.material.E), progress=True,
                                                         cache=cache or out))
    return dg.make_context(est, red, reg, mp, data, alts=alts), data, mp, info


def run(dataset: Path, out: Path, seed: int = 0, calibration: Path | None = None, cache: Path | None = None,
        progress: bool = True, device: Path | None = None, discretisation: bool = True):
    """Diagnose one dataset: (the diagnosis.json dict, also written to out; the
    calibration.diagnosis Context it ran on). device: the device file the recordings are of
    (default: the shipped device the dataset names); discretisation: False leaves that
    candidate out (it costs a second reduced chain, trained once and cached)."""
    from calibration import diagnosis as dg
    from calibration import identify as idf
    from fem_jax.files import atomic_write, write_json

    t0 = time.time()
    say = (lambda m: print(f"[diagnose {time.time() - t0:6.1f} s] {m}", flush=True)) if progress else (lambda m: None)
    ctx, data, mp, info = context(dataset, out, seed, calibration, cache, device, say, discretisation)
    est = ctx.est
    try:
        result = dg.diagnose(ctx, progress=say)
    except dg.NotEstimated as e:
        # said in the result files, not lost in a traceback: a validation run scores it as a miss
        doc = {"error": str(e), "ranking": [], "selected": [], "where": {}, "dataset": str(dataset), "rig": data.rig,
               "seed": seed, "wall_s": time.time() - t0}
        write_json(out / "diagnosis.json", doc)
        atomic_write(out / "report.md", f"# Diagnosis of {dataset}\n\nNot diagnosed: {e}\n")
        say(f"not diagnosed: {e}")
        return doc, ctx
    sw = result["weights"]
    say("where: slices of the held-out gap")
    base = dg.weighted(dg.evaluate(ctx, np.zeros(ctx.lay.size), ctx.nuisance0, "test", jacobian=False), sw)
    final = dg.weighted(dg.evaluate(ctx, result["phi"], result["nuisance"], "test", jacobian=False), sw)
    mech = dg.weighted(dg.evaluate(ctx, np.zeros(ctx.lay.size), ctx.nuisance0, "test", jacobian=False,
                                   use_camera_targets=True), sw)
    mask = base.ok & final.ok
    where_base = dg.where(ctx, base, mask, "test", mech)
    where_final = dg.where(ctx, final, mask, "test")
    K = ctx.sessions["test"].markers.shape[1]
    unweighted = lambda ev: float(np.mean(np.linalg.norm((ev.r[mask][:, :2 * K] / sw[:2 * K]).reshape(-1, K, 2), axis=-1)))
    force_err = lambda ev: float(np.mean(np.abs(ev.r[mask][:, -1] / sw[-1])) * idf.FORCE_SCALE)  # [N]
    meta = {"dataset": str(dataset), "rig": data.rig, "seed": seed, "calibration": {**info, "E": float(np.exp(mp.log_E)),
                                                                                    "scale": float(np.exp(mp.log_scale))},
            "marker_err_mm_base": unweighted(base), "marker_err_mm_final": unweighted(final),
            **({"force_err_n_base": force_err(base), "force_err_n_final": force_err(final)} if est.moving_contact else {}),
            "coverage_note": dg.coverage_note(where_base), "wall_s": time.time() - t0}
    doc = {"ranking": [{k: f[k] for k in ("effect", "verdict", "gap_reduction_pct", "params", "p_value", "statistic",
                                          "note", "path")} for f in result["ranking"]],
           "where": {"base": where_base, "with_named_effects": where_final},
           "selected": result["selected"], "gap_base": result["gap_base"], "gap_final": result["gap_final"],
           "paths": result["paths"],
           "frames": result["frames"], "untested": result["untested"], "screen_level": result["screen_level"],
           "thresholds": {"alpha": dg.ALPHA, "min_reduction": dg.MIN_REDUCTION, "block_s": dg.BLOCK_S},
           "weights": np.asarray(sw).tolist(),
           # the calibrated model with the named effects switched on (calibration.diagnosis.evaluate
           # and readings take this phi: what identification and deployment run with them on)
           "extended_model": {"log_E": float(result["nuisance"][0]), "log_scale": float(result["nuisance"][1]),
                              "effects": {c.name: dict(zip(c.params, np.asarray(result["phi"])[ctx.lay.slices[c.name]].tolist()))
                                          for c in ctx.lay.cands if c.name in result["selected"]}},
           **meta}
    write_json(out / "diagnosis.json", doc)
    atomic_write(out / "report.md", report_md(result, where_base, meta))
    plots(out, ctx, base, final, result)
    say(f"wrote {out}/diagnosis.json, report.md, diagnosis.png")
    return doc, ctx


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed of the regressor's training")
    ap.add_argument("--calibration", type=Path, default=None, help="a calibration.npz a previous run wrote")
    ap.add_argument("--cache", type=Path, default=None, help="folder of the cached reduced chain (default: --out)")
    ap.add_argument("--device", type=Path, default=None,
                    help="the device file (.toml) the recordings are of (default: the shipped one the dataset names)")
    ap.add_argument("--no-discretisation", action="store_true",
                    help="leave the discretisation candidate out (it trains a reduced chain of the refined mesh)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from fem_jax.files import keep_compiled_programs
    keep_compiled_programs((args.cache or args.out) / "jax_compiled")   # a rerun skips the compilations
    doc, _ = run(args.dataset, args.out, args.seed, args.calibration, args.cache, device=args.device,
                 discretisation=not args.no_discretisation)
    if "error" in doc:
        print(f"diagnose: {args.dataset}: {doc['error']}", file=sys.stderr)
        return 2
    print(json.dumps({"selected": doc["selected"], "ranking": [(f["effect"], f["verdict"]) for f in doc["ranking"]],
                      "gap_base": doc["gap_base"], "gap_final": doc["gap_final"], "wall_s": doc["wall_s"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
