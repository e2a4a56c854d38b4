"""Benchmark of the live bench: latency of the live loop with camera tracking and recording beside it, and a soak.

    python -m experiments.bench_live [--devices strip finger] [--speeds 1 10] [--seconds 30]
    python -m experiments.bench_live --soak 10 [--devices strip] [--faults-every 3]

--devices names rigs (strip, finger); each rig's device is the one its bundled recordings were
made of (their meta's "device": the finger rig's is the bellows finger, `finger_bellows`).
Each row plays a rig's bundled test session (`datasets/<rig>_realistic/test`, looped) out of
the firmware emulator (`experiments.lab.board`) on a pseudo-terminal at `speed` x real time, read
by the board reader over pyserial, while the camera thread tracks the device's rendered clip
(`datasets/<rig>_clip`, looped at 30 Hz, lossless PNG frames) and a journal records every
sample; the live loop estimates frame by frame with the main job's calibration
(`results/calibration_<rig>.npz`; run the main job first) on the deployment reduced model
(trained once, cached in results/cache). The finger's contact point follows the session's own
arm schedule (its meta "contacts"). Prints one JSON object per row: latency median / p99 / max
[ms] from a line's arrival to its estimate, the fraction of cold starts, lines skipped (the
newest line wins under overload), statuses, lines sent by the emulator and received by the
reader, journalled samples, camera frames tracked.

--soak MINUTES: one device at 10x (or --speeds' first) for that long with a fault of every kind
in turn every --faults-every seconds of the stream; adds lines lost (sent complete, never
received: only around a reconnection, when pyserial flushes the reopened port), the faults
injected and counted, and the process' resident memory at the start (after warm-up) and the end.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)


from calibration import dataset as ds  # noqa: E402
from calibration import identify as idf  # noqa: E402
from calibration import journal as jn  # noqa: E402
from calibration import live as lv  # noqa: E402
from calibration import tracker as tr  # noqa: E402
from calibration.board import BoardReader  # noqa: E402
from experiments.lab.board import BoardEmulator, periodic_faults  # noqa: E402
from fem_jax import devices as dv  # noqa: E402


def rss_mb() -> float:
    """The process' resident memory now [MB] (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def row(rig: str, speed: float, seconds: float, faults_every: float = 0.0, results=Path("results"),
        data=Path("datasets")) -> dict:
    rec = ds.load_recording(data / f"{rig}_realistic" / "test")
    dev = dv.load(rec.meta["device"])  # the rig's device, as the main job calibrated it
    cal = results / f"calibration_{rig}.npz"
    if not cal.exists():
        raise SystemExit(f"{cal}: missing; run the main job first (python -m experiments.joint_identification)")
    reg, mp, _ = idf.load_calibration(cal, dev)
    schedule = lv.Schedule(contacts=rec.meta["contacts"]) if dev.contact == "one" else None
    lm = lv.live_model(dev, reg, mp, rec.board, schedule.points() if schedule else (), results / "cache")
    fe = lv.FrameEstimator(lm)
    fe.warm_up()
    camera_json = json.loads((data / f"{rig}_realistic" / "camera.json").read_text())
    camera = (str(data / f"{rig}_clip" / "frame_%02d.png"), tr.CameraCalibration.from_dict(camera_json),
              len(dev.point_sets["markers"]), 30.0)
    faults = periodic_faults(seconds * speed, faults_every) if faults_every else ()
    with tempfile.TemporaryDirectory() as tmp:
        rates = {"sensor": rec.board["rate_hz"], "camera": 30.0} | ({"pressure": 100.0} if dev.has_pressure else {})
        journal = jn.Journal(Path(tmp) / "bench.journal", dev.id, "bench", "hand", rec.board, camera_json, rates)
        link = Path(tmp) / "board"
        mem0 = rss_mb()
        with BoardEmulator(rec, link, speed, faults, loop=True, keep_log=False) as emu:
            reader = BoardReader(str(link), stall_s=0.5)
            with open(Path(tmp) / "frames.jsonl", "w") as out:
                summary = lv.run_bench(reader, fe, journal, camera, schedule, out, duration_s=seconds)
            emu.finish()  # then read what is still in the terminal: every line sent is accounted for
            t_end = time.monotonic()
            while time.monotonic() - t_end < 0.5:
                reader.poll(0.05)
        journal.close()
        mem1 = rss_mb()
    fr = summary["frames"]
    out = {"device": rig, "device_id": dev.id, "speed": speed, "seconds": seconds, "latency_ms": fr["latency_ms"],
           "cold_fraction": fr["cold_fraction"], "frames": fr["frames"], "skipped": fr["skipped"], "status": fr["status"],
           "lines_sent": emu.sent, "lines_received": reader.stats.per_stream,
           "journalled": summary["journal"], "camera": summary["camera"], "board_overflow": emu.overflow,
           "reduced_modes": {str(x): int(rm.V.shape[1]) for x, (rm, _) in lm.problems.items()}}
    if faults_every:
        st = reader.stats.to_dict()
        sent = sum(emu.sent.values())
        out |= {"faults_injected": {k: sum(e[0] == k for e in emu.events) for k in sorted({e[0] for e in emu.events})},
                "reader": {k: st[k] for k in ("lines", "malformed", "bad_checksum", "resyncs", "gaps", "lost", "stalls",
                                              "reconnects", "clock_jumps", "board_restarts")},
                "lines_lost": sent - st["lines"], "rss_mb_start": round(mem0, 1),
                "rss_mb_end": round(mem1, 1)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", nargs="+", default=["strip", "finger"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[1.0, 10.0], help="playback rates (x real time)")
    ap.add_argument("--seconds", type=float, default=30.0, help="host seconds per row")
    ap.add_argument("--soak", type=float, default=0.0, help="minutes of a soak run (one device, the first speed)")
    ap.add_argument("--faults-every", type=float, default=3.0, help="soak: a fault every this many stream seconds")
    a = ap.parse_args(argv)
    if a.soak:
        speed = a.speeds[0] if a.speeds != [1.0, 10.0] else 10.0
        print(json.dumps(row(a.devices[0], speed, 60.0 * a.soak, a.faults_every)), flush=True)
        return 0
    for device in a.devices:
        for speed in a.speeds:
            print(json.dumps(row(device, speed, a.seconds)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
