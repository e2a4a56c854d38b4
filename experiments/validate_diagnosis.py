"""The diagnosis checked blind: run it on recordings whose effect it is not told, then score it
against the lab's truth (a benchmark; run it in the background).

    python -m experiments.validate_diagnosis [--rigs strip finger] [--out results/validate_diagnosis]
                                             [--reg-seeds 3] [--extras] [--cache DIR]

Step 0 (--extras): the recordings the bundle lacks, made with the lab into OUT/recordings/ (kept and
reused; `extra_plan`, fixed before any run): the no-effect condition at lab seeds 1-4, every effect
at twice and four times its realistic magnitude (`magnified`), a pair of effects at twice theirs, and a 5-minute
recording with sensor drift on. Every recording under OUT/recordings/ is part of steps 1 and 2.
Step 1 (blind): `experiments.diagnose.run` on each bundled recording of the rigs (datasets/<rig>_*,
the tracker's clip sets excepted), on the extra recordings, and on the no-effect recording with
--reg-seeds regressor training seeds; each result is kept in OUT/<run>/ and reused when present,
and a calibration.npz already there is reused (the benchmark resumes).
Step 2 (scoring, the only step that opens truth.json):
- detectability, decided here from the truth before the figures: an effect is detectable in its
  recording when its own contribution to the held-out gap (base model's mean marker error [mm],
  plus for the finger its mean force error [N] over 0.5 N) over the no-effect recording exceeds 3
  sigma of that gap's spread over the no-effect runs (regressor seeds; lab seeds where recorded);
  a recording the calibrated model estimates too few frames of to be diagnosed (diagnosis.json
  holds an "error") has an unbounded gap: detectable, and a miss, for nothing was named;
- the confusion matrix (true effect x first `present` effect, "none" where none; effects that
  name the twin's own model-form differences (`background`) are right anywhere, kept apart);
- top1_accuracy (among detectable single-effect recordings, the first present effect is the true
  one), false_present_rate (present verdicts on no-effect runs over candidates tested),
  location_accuracy (the "where" dimension that stands out most against the no-effect recording is
  diagnosis.EXPECTED_DIMENSION of the true effect), shrinkage_ratio (held-out reduction with the
  named effects over the reduction the true effect gives, fitted by the same machinery), and the
  recovered magnitudes of the effects found beside the truth's.
Prints one JSON line {top1_accuracy, false_present_rate, location_accuracy, shrinkage_ratio,
n_recordings, n_detectable, ...}; writes OUT/validation.json and OUT/confusion.png.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np


def _gap(doc) -> float:
    """The held-out gap in absolute units: mean marker error [mm] (+ finger force error / 0.5 N);
    unbounded where the calibrated model estimated too few frames to be diagnosed."""
    if "error" in doc:
        return float("inf")
    return float(doc["marker_err_mm_base"] + doc.get("force_err_n_base", 0.0) / 0.5)


def _dimension_spread(where: dict, dim: str) -> np.ndarray:
    if dim == "body":
        return np.array([v["share"] * len(where["body"]) for v in where["body"]])
    return np.array([v["excess"] if v["excess"] is not None else 1.0 for v in where[dim].values()])


def location(doc, none_doc) -> str | None:
    """The dimension of "where" that stands out most against the no-effect recording: the
    largest spread (max - min) of the slices' excess shares, minus the no-effect's."""
    best, out = -np.inf, None
    for dim in doc["where"].get("base", {}):   # (none where the run was not diagnosed)
        # coverage is where the data reach, not where an effect acts: no effect's expected dimension
        if dim in ("path", "force_share", "coverage") or dim not in none_doc["where"]["base"]:
            continue
        a, b = _dimension_spread(doc["where"]["base"], dim), _dimension_spread(none_doc["where"]["base"], dim)
        if a.shape != b.shape:
            continue
        v = np.ptp(a) - np.ptp(b)
        if v > best:
            best, out = v, dim
    return out


# the recordings the bundle lacks (step 0), fixed before any run: lab seeds of the no-effect
# condition; a pair of effects per rig (one on the sensor, one on another stream); sessions of the
# 5-minute drift recording (a per-minute drift is invisible in the bundle's 20-60 s sessions)
LAB_SEEDS = (1, 2, 3, 4)
PAIRS = {"strip": ("marker_offsets", "sensor_hysteresis"), "finger": ("ft_bias_drift", "sensor_hysteresis")}
# twice the realistic magnitude (the issue's), and four times: at 2x no strip effect but the marker
# offsets moved the held-out gap by more than the regressor's own seed-to-seed spread (session 23)
MAGNIFICATIONS = (2, 4)
DRIFT_SESSIONS = {"strip": {"train": 60.0, "val": 120.0, "test": 120.0},
                  "finger": {"sweep": 16.0, "train": 40.0, "val": 122.0, "test": 122.0}}


def magnified(params: dict, k: float) -> dict:
    """An effect's parameters at k times its magnitude: amplitudes, widths, offsets and angles
    times k; time constants kept; a stiffness ("k_*") over k (k times the compliance); a factor
    ("scale") k times as far from 1; Prony weights times k at their time constants."""
    out = {}
    for name, v in params.items():
        if name.endswith("tau_s"):
            out[name] = v
        elif name.startswith("k_"):
            out[name] = v / k
        elif name == "scale":
            out[name] = 1 + k * (v - 1)
        elif name == "prony":
            out[name] = [[k * g, tau] for g, tau in v]
        else:
            out[name] = k * v
    return out


def extra_plan(rig: str) -> list:
    """[(run name, lab config)] of step 0 for one rig (lab seed 0 unless named)."""
    from experiments.lab import config as lc

    plan = [(f"{rig}_none_lab{k}", lc.make_config(rig, (), k)) for k in LAB_SEEDS]
    at = lambda effects, k: {e: magnified(lc.REALISTIC[e], k) for e in effects}
    plan += [(f"{rig}_{e}_x{k}", lc.make_config(rig, (e,), 0, overrides=at([e], k)))
             for k in MAGNIFICATIONS for e in lc.APPLIES[rig]]
    plan.append((f"{rig}_pair_x2", lc.make_config(rig, PAIRS[rig], 0, overrides=at(PAIRS[rig], 2))))
    plan.append((f"{rig}_sensor_drift_5min", lc.make_config(rig, ("sensor_drift",), 0, DRIFT_SESSIONS[rig])))
    # instrument-only effects first: within one process they reuse the no-effect solves
    return sorted(plan, key=lambda p: any(e in lc.MECHANICAL for e in p[1].effects))


def record_extras(rigs, folder: Path, only=None) -> list:
    """Step 0: the extra recordings under folder (those present kept; only: just these run
    names); returns their dirs."""
    from experiments.lab import recorder

    dirs = []
    for rig in rigs:
        for name, cfg in extra_plan(rig):
            if only and name not in only:
                continue
            target = folder / name
            if not (target / "dataset.json").exists():
                t = time.time()
                recorder.record(cfg, target, name, progress=False)
                print(f"recorded {name} ({time.time() - t:.0f} s)", flush=True)
            dirs.append(target)
    return dirs


def background(truth_doc: dict) -> set:
    """The candidates that name one of the twin's own model-form differences, listed in its truth
    file (right on any recording, never a false "present"; the issue's "background"): its
    built-in stiffening (Yeoh c2, c3 > 0) and its finer mesh (`twin_dofs`). The recording's own
    effects are not background."""
    tw = truth_doc.get("twin", {})
    out = {"discretisation"} if truth_doc.get("twin_dofs") else set()
    if tw.get("c2", 0) or tw.get("c3", 0):
        out.add("material_stiffening")
    return out - set(truth_doc["config"]["effects"])


def blind_runs(root: Path, rigs, out: Path, reg_seeds: int, cache: Path, extras=(), discretisation: bool = True,
               score_only: bool = False):
    """Step 1: the diagnosis on every recording (no truth opened): the bundled ones under root and
    the extra dirs. Returns {run name: (dataset dir, regressor seed)} and keeps each result's
    directory under out."""
    from experiments import diagnose

    runs = {}
    for rig in rigs:
        for d in sorted(root.glob(f"{rig}_*")):
            if d.name.endswith("_clip") or not (d / "dataset.json").exists():
                continue
            runs[d.name] = (d, 0)
            if d.name == f"{rig}_none":
                for k in range(1, reg_seeds):
                    runs[f"{d.name}_seed{k}"] = (d, k)
    runs.update({d.name: (d, 0) for d in extras})
    if score_only:  # the runs diagnosed so far (e.g. by one process per dataset), nothing else
        return {n: v for n, v in runs.items() if (out / n / "diagnosis.json").exists()}, {}
    contexts = {}
    for i, (name, (d, seed)) in enumerate(runs.items()):
        target = out / name
        if (target / "diagnosis.json").exists():
            continue
        t = time.time()
        saved = target / "calibration.npz"
        doc, ctx = diagnose.run(d, target, seed=seed, cache=cache, progress=False,
                                calibration=saved if saved.exists() else None, discretisation=discretisation)
        contexts[name] = ctx
        print(f"[{i + 1}/{len(runs)}] {name}: named {doc['selected'] or 'nothing'} ({time.time() - t:.0f} s)", flush=True)
    return runs, contexts


def _members(calibration: Path) -> int | None:
    """The regressor members of a run's calibration file (1: one network, from before the
    ensembles), None where it is missing or unreadable."""
    from calibration import identify as idf
    try:
        return int(idf.read_checkpoint(calibration)[0].get("members", 1))
    except (OSError, idf.CheckpointError):
        return None


def score(root: Path, runs: dict, out: Path, contexts: dict, cache: Path, discretisation: bool = True) -> dict:
    """Step 2: the truth opened, the figures of the module docstring."""
    from calibration import diagnosis as dg
    from experiments import diagnose

    docs = {n: json.loads((out / n / "diagnosis.json").read_text()) for n in runs}
    truth = {n: json.loads((d / "truth.json").read_text()) for n, (d, _) in runs.items()}
    rows, confusion = [], {}
    for rig in sorted({doc["rig"] for doc in docs.values()}):
        none_runs = [n for n in docs if docs[n]["rig"] == rig and not truth[n]["config"]["effects"]]
        none_gaps = np.array([_gap(docs[n]) for n in none_runs])
        sigma = float(np.std(none_gaps, ddof=1)) if len(none_gaps) > 1 else float("nan")
        # the bundled no-effect recording at regressor seed 0 (a rig is named by its device id,
        # e.g. finger_bellows; its recordings by the lab's rig, finger_*)
        base_name = next(n for n in none_runs if runs[n][0].name.endswith("_none") and runs[n][1] == 0)
        base_none, prefix = docs[base_name], base_name[:-len("_none")]
        for n, doc in docs.items():
            if doc["rig"] != rig:
                continue
            effects = sorted(truth[n]["config"]["effects"])
            true = "none" if not effects else effects[0] if len(effects) == 1 else "several"
            # the twin's model-form differences named present are right, and kept apart
            bg = background(truth[n])
            present = [f["effect"] for f in doc["ranking"] if f["verdict"] == "present"]
            named = [e for e in present if e not in bg]
            contribution = _gap(doc) - _gap(base_none)
            row = {"run": n, "rig": rig, "prefix": prefix, "true": true, "true_params": truth[n]["config"]["effects"],
                   "named": named, "named_background": [e for e in present if e in bg],
                   "first_present": named[0] if named else "none",
                   "contribution": contribution, "sigma_none": sigma,
                   "detectable": bool(true not in ("none", "several") and contribution > 3 * sigma),
                   "candidates_tested": len(doc["ranking"]),
                   "regressor_members": _members(out / n / "calibration.npz"),
                   # not modelled, or no stream shows it here (viscoelasticity without a force)
                   "untested": (true not in ("none", "several") and "error" not in doc
                                and true not in {f["effect"] for f in doc["ranking"]}),
                   "not_diagnosed": doc.get("error")}
            if true == "several":
                # a pair or the realistic recording: which of its effects were named, and what else
                row["named_true"] = [e for e in named if e in effects]
                row["named_wrong"] = [e for e in named if e not in effects]
            if true not in ("none", "several"):
                row["location"] = location(doc, base_none)
                row["location_expected"] = dg.EXPECTED_DIMENSION.get(true)
                found = next((f for f in doc["ranking"] if f["effect"] == true), None)
                row["recovered"] = found["params"] if found and found["verdict"] == "present" else None
                if row["detectable"] and not row["untested"] and named:
                    ctx = contexts.get(n) or diagnose.context(runs[n][0], out / n, runs[n][1],
                                                              out / n / "calibration.npz", cache,
                                                              discretisation=discretisation)[0]
                    red_true, _ = dg.reduction_with(ctx, [true])
                    # on the path the true effect is tested on (the chain, or the mechanics path)
                    path = doc.get("paths", {}).get(dg.path_of(ctx, next(c for c in ctx.lay.cands if c.name == true)),
                                                    {"gap_base": doc["gap_base"], "gap_final": doc["gap_final"]})
                    red_named = path["gap_base"] and 1 - path["gap_final"] / path["gap_base"]
                    row["shrinkage_ratio"] = float(red_named / red_true) if red_true > 0 else None
            rows.append(row)
            confusion.setdefault(true, {}).setdefault(row["first_present"], 0)
            confusion[true][row["first_present"]] += 1
    single = [r for r in rows if r["detectable"]]
    nones = [r for r in rows if r["true"] == "none"]
    located = [r for r in rows if r["detectable"] and r.get("location_expected")]
    shrink = [r["shrinkage_ratio"] for r in rows if r.get("shrinkage_ratio") is not None]
    # recordings of several effects: what was named against each effect's own contribution,
    # measured on its single-effect recording at the same magnitude (the bundle's: 1x; pairs: 2x)
    own = {r["run"]: r["contribution"] for r in rows}
    several = {}
    for r in rows:
        if r["true"] != "several":
            continue
        tag = "_x2" if r["run"].endswith("_x2") else ""
        several[r["run"]] = {"named": r["named"], "named_wrong": r["named_wrong"],
                             "contributions": {e: own.get(f"{r['prefix']}_{e}{tag}")
                                               for e in sorted(r["true_params"])}}
    summary = {
        "top1_accuracy": float(np.mean([r["first_present"] == r["true"] for r in single])) if single else None,
        "false_present_rate": float(sum(len(r["named"]) for r in nones) / max(1, sum(r["candidates_tested"] for r in nones))),
        "location_accuracy": float(np.mean([r["location"] == r["location_expected"] for r in located])) if located else None,
        "shrinkage_ratio": float(np.mean(shrink)) if shrink else None,
        "n_recordings": len(rows),
        "n_detectable": {rig: sum(r["detectable"] for r in rows if r["rig"] == rig) for rig in {r["rig"] for r in rows}},
        "n_untested_effects_recorded": sum(r["untested"] for r in rows),
        # a rig's runs compare only when calibrated alike
        "regressor_members": {rig: sorted({r["regressor_members"] for r in rows if r["rig"] == rig}, key=str)
                              for rig in {r["rig"] for r in rows}},
    }
    return {"summary": summary, "confusion": confusion, "several": several, "rows": rows}


def plot_confusion(confusion: dict, path: Path) -> None:
    """The confusion matrix (true effect x first `present` effect, counts) as an image."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true = sorted(confusion)
    named = sorted({n for row in confusion.values() for n in row} | {"none"})
    M = np.array([[confusion[t].get(n, 0) for n in named] for t in true])
    fig, ax = plt.subplots(figsize=(1.2 + 0.55 * len(named), 1.0 + 0.45 * len(true)))
    ax.imshow(M, cmap="Blues")
    for i, j in zip(*np.nonzero(M)):
        ax.text(j, i, str(M[i, j]), ha="center", va="center")
    ax.set_xticks(range(len(named)), named, rotation=60, ha="right")
    ax.set_yticks(range(len(true)), true)
    ax.set_xlabel("first effect named present")
    ax.set_ylabel("withheld effect (truth)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("datasets"))
    ap.add_argument("--rigs", nargs="+", default=["strip", "finger"])
    ap.add_argument("--out", type=Path, default=Path("results/validate_diagnosis"))
    ap.add_argument("--reg-seeds", type=int, default=3, help="regressor seeds on the no-effect recording (noise spread)")
    ap.add_argument("--extras", action="store_true", help="first make the missing recordings of step 0 (those made are always used)")
    ap.add_argument("--record-only", action="store_true", help="make the extra recordings (step 0) and stop")
    ap.add_argument("--only", nargs="*", help="step 0: only these extra recordings (e.g. finger_pair_x2)")
    ap.add_argument("--cache", type=Path, default=None, help="folder of the cached reduced chains (default OUT/cache)")
    ap.add_argument("--no-discretisation", action="store_true", help="leave that candidate out (diagnose's option)")
    ap.add_argument("--score-only", action="store_true", help="score the runs already diagnosed under OUT, run none")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from fem_jax.files import write_json

    t0 = time.time()
    cache = args.cache or args.out / "cache"
    from fem_jax.files import keep_compiled_programs
    keep_compiled_programs(cache / "jax_compiled")
    folder = args.out / "recordings"
    if args.extras or args.record_only:
        record_extras(args.rigs, folder, args.only)
    if args.record_only:
        return 0
    # every extra recording made so far is diagnosed and scored, with --extras or without
    extras = sorted(d for rig in args.rigs for d in folder.glob(f"{rig}_*") if (d / "dataset.json").exists())
    disc = not args.no_discretisation
    runs, contexts = blind_runs(args.data, args.rigs, args.out, args.reg_seeds, cache, extras, disc, args.score_only)
    result = score(args.data, runs, args.out, contexts, cache, disc)
    result["summary"]["wall_s"] = time.time() - t0
    write_json(args.out / "validation.json", result)
    plot_confusion(result["confusion"], args.out / "confusion.png")
    for r in result["rows"]:
        print(f"{r['run']:32s} true {r['true']:20s} named {','.join(r['named']) or '-':30s} "
              f"contribution {r['contribution']:+.4f} (3 sigma {3 * r['sigma_none']:.4f}) "
              f"{'detectable' if r['detectable'] else ''} loc {r.get('location')}/{r.get('location_expected')}")
    print("confusion (true: {first present: count}):", json.dumps(result["confusion"]))
    print(json.dumps(result["summary"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
