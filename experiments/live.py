"""The live estimate loop: sensor board (+ pressure) -> regressor -> reduced estimator -> shape and force.

    python -m experiments.live --port /dev/ttyACM0 --device finger_bellows --calibration results/calibration_finger.npz \\
        --board board.json --pad 42.5 --out live/frames.jsonl [--camera 0 --camera-calibration camera.json]

The calibration is the one the main job writes (`results/calibration_<rig>.npz`, rig strip or finger) or a
diagnosis' `calibration.npz`. The contact point is the user's to give (a device with one contact
a frame): `--pad X_MM`, a known pad as the paper's arm pushes, or `--schedule FILE.json`, a list
of {"t_start", "t_end", "pad_x_m"} on the stream's clock (seconds since its first line; an arm
recording's meta "contacts" has this form). Writes one JSON line per frame to --out
(`calibration.live.FRAME_FIELDS`), the raw input beside it (`<out>.journal`, see
experiments.record: `record --recover` makes it a dataset when a camera ran), a one-line progress
on stderr, `--plot PNG` (force / tip over time, latency histogram) and, at the end, a summary (JSON
on stdout): latency median / p99, the fraction of cold starts, skipped lines (the newest line
wins under overload), statuses and the reader's statistics.
"""
from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

from experiments.record import add_source_args, journal_path_for, open_bench


def plot(frames_file: Path, png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from fem_jax.files import atomic_write

    recs = [json.loads(line) for line in frames_file.read_text().splitlines() if line.strip()]
    ok = [r for r in recs if r["status"] == "ok"]
    if not ok:
        return
    t = np.array([r["t_s"] for r in ok]) - recs[0]["t_s"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    tip = np.array([r["tip_xz_m"] for r in ok]) * 1e3
    axes[0].plot(t, tip[:, 1], "-")
    axes[0].set(xlabel="time [s]", ylabel="tip z [mm]", title="estimated tip")
    if ok[0]["force_n"] is not None:
        axes[1].plot(t, [r["force_n"] for r in ok], "-")
        axes[1].set(xlabel="time [s]", ylabel="contact force [N]", title="estimated force")
    else:
        axes[1].plot(tip[:, 0], tip[:, 1], ".", ms=2)
        axes[1].set(xlabel="tip x [mm]", ylabel="tip z [mm]", title="tip workspace")
    axes[2].hist([r["latency_ms"] for r in ok], bins=60)
    axes[2].set_xlabel("latency, line arrival -> estimate [ms]")
    axes[2].set_ylabel("frames")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write(png, buf.getvalue())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_source_args(ap)
    ap.add_argument("--calibration", type=Path, required=True, help="calibration_<device>.npz (the main job's)")
    ap.add_argument("--pad", type=float, default=None, help="the contact point [mm] (one contact a frame)")
    ap.add_argument("--schedule", type=Path, default=None, help="contacts over time (JSON list, see above)")
    ap.add_argument("--out", type=Path, required=True, help="frames, one JSON line each (a new file)")
    ap.add_argument("--cache", type=Path, default=Path("results/cache"), help="trained reduced models")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the run, written at the end")
    ap.add_argument("--session", default="live", help="the journal's session name")
    a = ap.parse_args(argv)

    import jax
    jax.config.update("jax_enable_x64", True)
    from calibration import identify as idf
    from calibration import live as lv

    if a.out.exists():
        ap.error(f"--out {a.out}: exists; the output of a run is never overwritten")
    reader, dev, journal, camera = open_bench(a, journal_path_for(a.out), a.session, "hand")
    reg, mp, _ = idf.load_calibration(a.calibration, dev)
    schedule = None
    if dev.contact == "one":
        if (a.pad is None) == (a.schedule is None):
            ap.error(f"device {dev.id!r} has one contact a frame: give --pad X_MM or --schedule FILE")
        schedule = lv.Schedule(a.pad / 1e3) if a.pad is not None else lv.Schedule.from_file(a.schedule)
    print(f"{dev.id}: training / loading the reduced model(s) ...", file=sys.stderr)
    lm = lv.live_model(dev, reg, mp, journal.header["board"], schedule.points() if schedule else (), a.cache)
    fe = lv.FrameEstimator(lm)
    fe.warm_up()
    print(f"live on {a.port}: frames to {a.out} (Ctrl-C to stop)", file=sys.stderr)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "x") as out:
        summary = lv.run_bench(reader, fe, journal, camera, schedule, out, a.duration)
    journal.close()
    if a.plot:
        plot(a.out, a.plot)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
