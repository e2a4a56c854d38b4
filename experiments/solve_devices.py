"""Solve devices under their nominal loads (their device files' [nominal] tables) and write the results.

    python -m experiments.solve_devices [--out results] [--devices strip finger my_robot.toml]

Writes <out>/<device>_<case>.vtu (displacement and stress, for ParaView), a PNG of the
deformed shapes (side view, x-z plane) and <out>/solve_devices.json with the tip
displacements, Newton iterations and convergence flags. A device with a chamber pressure is
solved at its nominal pressure alone first. The shipped nominal loads (DESIGN.md): the
strip's tip force for ~20 % tip deflection; the finger at 1.8 kPa x
parametric.FINGER_PRESSURE_SCALE, alone and with 5 N at mid-length.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import fem_jax as fj  # noqa: E402
from fem_jax import devices as dv  # noqa: E402
from fem_jax.files import write_json  # noqa: E402


def _case(model, params, label):
    res, U = fj.solve_full(model, params)
    tip = fj.effector_positions(model, U, "tip")[0] - fj.effector_positions(model, jnp.zeros_like(U), "tip")[0]
    row = dict(case=label, converged=bool(res.converged), newton_iters=int(res.iterations),
               load_factor=float(res.load_factor), tip_displacement_mm=np.round(1e3 * np.asarray(tip), 3).tolist())
    if model.bars.shape[0]:
        row["constraint_length_error_pct"] = round(100 * float(fj.constraint_length_error(model, U)), 5)
    print(json.dumps(row), flush=True)
    return row, U


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--devices", nargs="+", default=["strip", "finger"], help="shipped ids or device files (.toml)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = []
    fig, axes = plt.subplots(1, len(args.devices), figsize=(5.5 * len(args.devices), 4), squeeze=False)
    for ax, dev in zip(axes[0], map(dv.load, args.devices)):
        device = dev.id
        model = dv.device_model(dev)
        params = dv.nominal_params(model, dev)
        loads = [("nominal", params)]
        if dev.has_pressure:  # the pressure alone first
            loads = [(f"{float(params.pressure) / 1e3:g} kPa", params._replace(forces=jnp.zeros_like(params.forces)))] + loads
        X = np.asarray(model.nodes)
        ax.scatter(1e3 * X[:, 0], 1e3 * X[:, 2], s=2, c="0.75", label="undeformed")
        for (label, p), colour in zip(loads, ["tab:blue", "tab:red"]):
            row, U = _case(model, p, f"{device} {label}")
            cases.append(row)
            x = X + np.asarray(U)
            ax.scatter(1e3 * x[:, 0], 1e3 * x[:, 2], s=2, c=colour, label=f"{label}{'' if row['converged'] else ' (NOT converged)'}")
            fj.write_vtu(out / f"{device}_{label.replace(' ', '_').replace('.', 'p')}.vtu", model, U, p)
        ax.set(title=f"{device}: {model.static.n_free} DOFs {model.static.mesh.element}", xlabel="x [mm]",
               ylabel="z [mm]", aspect="equal")
        ax.legend(loc="best", fontsize=8, markerscale=4)
    fig.tight_layout()
    fig.savefig(out / "deformed_shapes.png", dpi=130)
    write_json(out / "solve_devices.json", cases)
    print(f"wrote {out}/*.vtu, {out}/deformed_shapes.png, {out}/solve_devices.json")


if __name__ == "__main__":
    main()
