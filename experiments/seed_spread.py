"""How much of a figure is the regressor's training draw: the main job over several seeds.

    python -m experiments.seed_spread [--seeds 0 1 2] [--data datasets] [--out results/seeds]

Runs `experiments.joint_identification` once per seed (the PRNG key of the regressors'
training and of the joint fit's minibatches; the data and everything else are the same) into
<out>/seed_<k>/ -- a seed whose identification.json exists is not run again, and a killed run
resumes from its joint checkpoints -- then reports every figure of the README table as
mean +- sd over the seeds (sample sd, n - 1), and joint against staged per seed (paired:
the mean of joint - staged and its sd; negative is better for errors). Writes
<out>/seed_spread.json (atomically) and prints it.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

FIGURES = ("strip_last_covered_pct", "strip_tip_pct", "finger_tip_pct", "force_err_sensor_pct",
           "force_err_camera_pct", "finger_E_identified_pa", "scale_factor")


def mean_sd(x) -> dict:
    """{"mean", "sd", "n"} of the values x (sd: sample, n - 1; None for a single value)."""
    x = np.asarray(x, float)
    return {"mean": float(x.mean()), "sd": float(x.std(ddof=1)) if len(x) > 1 else None, "n": int(len(x))}


def spread(summaries: list[dict]) -> dict:
    """Per figure: staged and joint mean +- sd over the runs' identification.json summaries,
    and the paired difference joint - staged."""
    out = {}
    for name in FIGURES:
        staged = [s["staged"][name] for s in summaries]
        joint = [s["joint"][name] for s in summaries]
        out[name] = {"staged": mean_sd(staged), "joint": mean_sd(joint),
                     "joint_minus_staged": mean_sd(np.subtract(joint, staged)),
                     "per_seed": {"staged": staged, "joint": joint}}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--data", type=Path, default=Path("datasets"))
    ap.add_argument("--out", type=Path, default=Path("results/seeds"))
    args = ap.parse_args(argv)
    if len(set(args.seeds)) < 2:
        raise SystemExit("seed_spread: give at least two different seeds (--seeds 0 1 2)")
    from experiments import joint_identification as ji
    from fem_jax.files import write_json

    summaries = []
    for seed in args.seeds:
        out = args.out / f"seed_{seed}"
        done = out / "identification.json"
        if not done.exists():
            print(f"seed {seed}: running the main job into {out}", flush=True)
            ji.main(["--data", str(args.data), "--out", str(out), "--seed", str(seed)])
        summary = json.loads(done.read_text())
        if summary.get("seed", seed) != seed:
            raise SystemExit(f"seed_spread: {done} holds seed {summary['seed']}, not {seed}")
        summaries.append(summary)
    result = {"seeds": args.seeds, "figures": spread(summaries),
              "wall_s_per_seed": [s["wall_s"] for s in summaries]}
    write_json(args.out / "seed_spread.json", result)
    print(json.dumps({k: {"staged": (round(v["staged"]["mean"], 4), v["staged"]["sd"] and round(v["staged"]["sd"], 4)),
                          "joint": (round(v["joint"]["mean"], 4), v["joint"]["sd"] and round(v["joint"]["sd"], 4)),
                          "joint-staged": (round(v["joint_minus_staged"]["mean"], 4),
                                           v["joint_minus_staged"]["sd"] and round(v["joint_minus_staged"]["sd"], 4))}
                      for k, v in result["figures"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
