"""Record synthetic datasets with the lab (experiments/lab): one configuration, a sweep, or the bundle.

    python -m experiments.make_datasets --config experiments/lab/configs/finger_realistic.json --out /tmp/finger
    python -m experiments.make_datasets --config CFG --sweep gravity.tilt_deg=0,2,4 --out /tmp/tilt
    python -m experiments.make_datasets --bundle --out datasets     # what datasets/ holds
    python -m experiments.make_datasets --bundle --rig finger --finger-body finger_bellows --out /tmp/b

Every run is reproducible by the configuration's seed and never overwrites a dataset (an
existing target is an error). The bundle records, per rig, the no-effect condition, the default
realistic one and each single effect that applies; recordings of the same rig share the
mechanical solves wherever an effect acts on the instruments only.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax


def _bundle_plan(seed: int, bodies: dict | None = None):
    """[(dataset name, config)] of the bundle; bodies {rig: body} (default: each rig's first)."""
    from experiments.lab import config as lc

    plan = []
    for rig in ("strip", "finger"):
        body = (bodies or {}).get(rig, "")
        plan.append((f"{rig}_none", lc.make_config(rig, (), seed, body=body)))
        plan.append((f"{rig}_clip", lc.make_config(rig, (), seed, body=body)))  # rendered frames for the tracker
        plan.append((f"{rig}_realistic", lc.realistic_config(rig, seed, body)))
        # instrument-only effects first: they reuse the no-effect solves
        effects = sorted(lc.APPLIES[rig], key=lambda e: e in lc.MECHANICAL)
        plan += [(f"{rig}_{e}", lc.make_config(rig, (e,), seed, body=body)) for e in effects]
    return plan


def bundle_table(root: Path) -> str:
    """Markdown table of the datasets under root (from their dataset.json / meta.json only)."""
    from calibration import dataset as ds

    rows = ["| dataset | device | effects | sessions (duration s) | size |", "|---|---|---|---|---|"]
    for d in sorted(p for p in Path(root).iterdir() if (p / "dataset.json").exists()):
        data = ds.load_dataset(d)
        sessions = ", ".join(f"{k} {r.meta['duration_s']:.0f}" for k, r in data.recordings.items())
        effects = data.description.split("effects: ")[-1].split(", seed")[0]
        size = sum(f.stat().st_size for f in d.rglob("*") if f.is_file() and f.name != "truth.json")
        rows.append(f"| `{d.name}` | {data.device} | {effects} | {sessions} | {size / 1e3:.0f} kB |")
    return "\n".join(rows)


def _parse_sweep(text: str):
    try:
        target, values = text.split("=")
        effect, param = target.split(".")
        return effect, param, [float(v) for v in values.split(",")]
    except ValueError:
        raise SystemExit(f"--sweep {text!r}: expected EFFECT.PARAM=v1,v2,...")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, help="effect configuration (JSON, see experiments/lab/config.py)")
    ap.add_argument("--out", type=Path, required=True, help="new dataset directory (bundle/sweep: parent directory)")
    ap.add_argument("--sweep", help="EFFECT.PARAM=v1,v2,...: one dataset per magnitude")
    ap.add_argument("--bundle", action="store_true", help="record the bundled set of datasets into --out")
    ap.add_argument("--only", nargs="*", help="with --bundle: record only these names")
    ap.add_argument("--rig", choices=("strip", "finger"), help="with --bundle: only this rig's datasets")
    ap.add_argument("--finger-body", default="", help="with --bundle: the finger rig's body (experiments.lab.twin.BODIES; "
                    "default its first)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--list", action="store_true", help="print a markdown table of the datasets in --out")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from experiments.lab import config as lc
    from experiments.lab import recorder

    t0 = time.time()
    if args.list:
        print(bundle_table(args.out))
        return 0
    if args.bundle:
        args.out.mkdir(parents=True, exist_ok=True)
        done = {}
        for name, cfg in _bundle_plan(args.seed, {"finger": args.finger_body}):
            if (args.only and name not in args.only) or (args.rig and cfg.rig != args.rig):
                continue
            target = args.out / name
            if target.exists():
                print(f"skip {target} (exists; never overwritten)")
                continue
            t1 = time.time()
            if name.endswith("_clip"):
                recorder.record_clip(cfg, target)
            else:
                recorder.record(cfg, target, name)
            done[name] = round(time.time() - t1, 1)
            print(json.dumps({"dataset": name, "wall_s": done[name]}), flush=True)
        print(json.dumps({"bundle_wall_s": round(time.time() - t0, 1), "datasets": done}))
        return 0
    if args.config is None:
        ap.error("--config is required (or --bundle)")
    cfg = lc.load_config(args.config)
    if args.sweep:
        effect, param, values = _parse_sweep(args.sweep)
        args.out.mkdir(parents=True, exist_ok=True)
        for v in values:
            over = {e: dict(p) for e, p in cfg.effects.items()}
            over.setdefault(effect, dict(lc.REALISTIC.get(effect, {})))[param] = v
            c = lc.make_config(cfg.rig, tuple(over), cfg.seed, cfg.sessions, cfg.keyframe_hz, over, cfg.body)
            target = args.out / f"{effect}_{param}_{v:g}"
            recorder.record(c, target)
            print(json.dumps({"dataset": str(target), effect + "." + param: v}), flush=True)
    else:
        recorder.record(cfg, args.out)
        print(json.dumps({"dataset": str(args.out), "wall_s": round(time.time() - t0, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
