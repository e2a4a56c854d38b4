"""Live: the sensor board (and the camera) -> regressor -> reduced estimator, frame by frame.

`live_model` builds what a frame needs from a calibration: the device's estimator at the
calibrated E and scale and, per contact point used, the deployment reduced model of it
(`fem_jax.reduced`, the device file's [reduced] training; cached on disk under a fingerprint of
the model's arrays -- mesh, law, pads re-pointed at the contact point -- E, scale, the inverse
problem and the training options: `reduced.fingerprint`, so a stale one is never used).
`FrameEstimator` holds a stream's state: the regressor's window of resistances (the strip's CNN
needs 5 frames: the first are "warming_up"), the newest pressure, the warm start. `run_bench`
runs a board reader (and optionally a camera tracker) in their own threads, journals every raw
sample (`calibration.journal`: nothing is lost), and estimates frame by frame.

Overload policy: the newest line wins. When sensor lines arrive faster than frames are
estimated, every line still enters the journal and the regressor's window, but only the newest
is estimated; the others are counted as `skipped` (never silently dropped). A frame whose input
is bad (a saturated or non-finite reading, a pressure outside the estimator's range), whose
estimate did not converge or fits poorly is written with its status and the loop goes on; the
next frame then starts cold (counted: `cold`).

Output: one JSON object per estimated frame (`FRAME_FIELDS`), with the line's board time, its
arrival on the host clock, the estimate's latency (arrival -> estimate) and status. Units: SI (m,
N, Pa, s), latency in ms.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import multiprocessing
import queue
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fem_jax import devices as dv
from fem_jax import inverse as inv

from . import chain as ch
from . import identify as idf
from . import regressors as rg
from .board import BoardReader
from .dataset import resistance_ohm

__all__ = ["FRAME_FIELDS", "FrameEstimator", "FrameStats", "LiveModel", "Schedule", "live_model", "run_bench"]

FRAME_FIELDS = ("seq", "t_board_s", "t_s", "t_host_s", "latency_ms", "status", "warm", "skipped", "pad_x_m",
                "pressure_pa", "force_n", "tip_xz_m", "markers_xz_m")
"""Fields of a frame record: the line's seq, board time [s] (as sent, t_board_s, and continuous,
t_s), host arrival [s]; latency_ms from arrival to estimate; status ("ok", "warming_up",
"bad_input", or the estimator's failure: "max_iterations", "qp_failed", "equilibrium_failed",
"poor_fit"); warm (warm-started); skipped (lines not estimated before this one); the contact
point [m] (null: every pad), pressure [Pa], contact force [N] (null without one), tip and markers
(x, z) [m] (null when not estimated)."""


@dataclasses.dataclass(frozen=True, eq=False)
class LiveModel:
    """est: the device's Estimator; regressor, mp: the calibration; params: fem Params at it;
    board: the board's settings (for counts -> resistance); problems: contact point x [m] (None
    for a device whose every pad is estimated) -> (ReducedModel, InverseSpec); targets: jitted
    regressor input -> shape targets; window: resistance frames per input (1: per frame)."""

    est: ch.Estimator
    regressor: object
    mp: ch.ModelParams
    params: object
    board: dict
    problems: dict
    targets: object
    window: int


def _reduced_problem(est: ch.Estimator, params, pad_x, training: dict, cache: Path | None,
                     progress: bool):
    """The deployment reduced model of the estimator at contact point pad_x (None: all pads),
    trained at params, from the cache when one was saved there from exactly the same model,
    material, problem and training (`fem_jax.reduced.cached_reduced`)."""
    from fem_jax import reduced as rd

    spec = dataclasses.replace(est.spec, qp="jax")
    model = est.model_for(pad_x)
    rm = rd.cached_reduced(cache, f"live_{est.device.id}", model, spec, params, training,
                           lambda: rd.build_reduced(model, spec, params, **training, progress=progress))
    return rm, spec


def live_model(device, regressor, mp: ch.ModelParams, board: dict, pads=(), cache: Path | None = None,
               training: dict | None = None, progress: bool = True) -> LiveModel:
    """Everything a live frame needs (see the module docstring). device: a Device or its id/path;
    pads: the contact points [m] the stream will use (a device with one contact a frame; ignored
    otherwise); cache: directory of trained reduced models (None: train afresh); training:
    overrides of the device file's reduced-model training options (reduced.build_reduced)."""
    dev = device if isinstance(device, dv.Device) else dv.load(device)
    est = ch.make_estimator(dev)
    params = ch.canonical_params(ch.fem_params(est, mp))
    points = sorted({float(x) for x in pads}) if est.moving_contact else [None]
    if est.moving_contact and not points:
        raise ValueError(f"{dev.id}: one contact a frame: give the contact points the stream uses "
                         f"(of {[round(x * 1e3, 1) for x in est.pad_x]} mm)")
    training = dv.reduced_training(dev) | (training or {})
    problems = {x: _reduced_problem(est, params, x, training, cache, progress) for x in points}
    window = idf.WINDOW if dev.readout["regressor"] == "cnn_window" else 1
    targets = jax.jit(lambda x: rg.apply(regressor, x[None])[0])
    return LiveModel(est, regressor, mp, params, dict(board), problems, targets, window)


class Schedule:
    """The contact point of each moment: a fixed point, or a list of contacts {"t_start", "t_end",
    "pad_x_m"} [s, m] on the stream's clock (seconds since its first line; the format of an arm
    recording's meta "contacts"), the nearest contact in time between them."""

    def __init__(self, pad_x: float | None = None, contacts=()):
        self.pad_x, self.contacts = pad_x, sorted(contacts, key=lambda c: c["t_start"])
        if pad_x is None and not self.contacts:
            raise ValueError("a schedule needs a contact point or a list of contacts")

    @classmethod
    def from_file(cls, path) -> "Schedule":
        try:
            contacts = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: unreadable contact schedule ({e})") from None
        for i, c in enumerate(contacts if isinstance(contacts, list) else [None]):
            if not isinstance(c, dict) or not all(isinstance(c.get(k), (int, float)) for k in ("t_start", "t_end", "pad_x_m")):
                raise ValueError(f"{path}: contacts[{i}]: expected {{'t_start': s, 't_end': s, 'pad_x_m': m}}, got {c!r}")
        return cls(contacts=contacts)

    def points(self) -> list[float]:
        return [self.pad_x] if self.pad_x is not None else sorted({float(c["pad_x_m"]) for c in self.contacts})

    def __call__(self, t: float) -> float:
        if self.pad_x is not None:
            return self.pad_x
        dist = [0.0 if c["t_start"] <= t <= c["t_end"] else min(abs(t - c["t_start"]), abs(t - c["t_end"]))
                for c in self.contacts]
        return float(self.contacts[int(np.argmin(dist))]["pad_x_m"])


class FrameEstimator:
    """A stream's estimation state over a LiveModel: `push(sample)` every board sample (sensor and
    pressure) in arrival order; `estimate(sample, pad_x)` the frame of a sensor sample pushed."""

    def __init__(self, lm: LiveModel):
        self.lm = lm
        self.window = collections.deque(maxlen=lm.window)
        self.pressure = float("nan")
        self.previous, self.previous_pad = None, None
        self.cold = 0

    def push(self, sample) -> None:
        if sample.stream == "pressure":
            self.pressure = float(sample.values[0])
            return
        # a saturated or out-of-range count reads NaN: that frame, and those whose window holds it, are bad input
        self.window.append(resistance_ohm(sample.values, self.lm.board, invalid="nan"))

    def warm_up(self) -> None:
        """Compile the regressor and every reduced problem once, on a frame at rest."""
        for x, (rm, spec) in self.lm.problems.items():
            kv = ch.known_values(self.lm.est, 0.0) if self.lm.est.device.has_pressure else ()
            x_in = np.ones((self.lm.window, len(self.lm.regressor.norm.x_mean)) if self.lm.window > 1
                           else len(self.lm.regressor.norm.x_mean)) * 1e4
            target = np.asarray(self.lm.targets(jnp.asarray(x_in)))
            inv.estimate(rm, spec, self.lm.params, target, kv, check=False).status.block_until_ready()

    def estimate(self, sample, pad_x: float | None) -> dict:
        lm, est = self.lm, self.lm.est
        rec = {"seq": sample.seq, "t_board_s": sample.t_board_s, "t_s": sample.t_s, "t_host_s": sample.t_host_s,
               "pad_x_m": pad_x if est.moving_contact else None,
               "pressure_pa": self.pressure if est.device.has_pressure else None,
               "force_n": None, "tip_xz_m": None, "markers_xz_m": None, "warm": False}
        if len(self.window) < lm.window or (est.device.has_pressure and not np.isfinite(self.pressure)):
            return rec | {"status": "warming_up"}
        x = np.stack(self.window) if lm.window > 1 else self.window[-1]
        try:
            if not np.all(np.isfinite(x)):
                raise ValueError("a saturated or non-finite reading")
            kv = ch.known_values(est, self.pressure) if est.device.has_pressure else ()
        except ValueError:
            self.previous = None
            return rec | {"status": "bad_input"}
        key = pad_x if est.moving_contact else None
        rm, spec = lm.problems[key]
        prev = self.previous if self.previous_pad == key else None
        self.cold += prev is None
        target = lm.targets(jnp.asarray(x))
        res = inv.estimate(rm, spec, lm.params, target, kv, previous=prev, check=False)
        status = inv.Status(int(res.status))
        markers = np.asarray(res.markers)[:, (0, 2)]
        ok = status == inv.Status.CONVERGED
        self.previous, self.previous_pad = (res, key) if ok else (None, None)
        return rec | {"status": "ok" if ok else status.name.lower(), "warm": prev is not None,
                      "force_n": float(res.lam[est.n_known]) if est.moving_contact and ok else None,
                      "tip_xz_m": markers[-1].tolist() if ok else None,
                      "markers_xz_m": markers.tolist() if ok else None}


class FrameStats:
    """Running statistics of a live stream in constant memory: latency [ms] in a histogram of
    LATENCY_BIN_MS bins up to LATENCY_MAX_MS (percentiles exact to a bin; longer ones counted in
    the last), status counts, skipped lines, cold starts."""

    LATENCY_BIN_MS, LATENCY_MAX_MS = 0.01, 2000.0

    def __init__(self):
        self.hist = np.zeros(int(self.LATENCY_MAX_MS / self.LATENCY_BIN_MS) + 1, np.int64)
        self.status: collections.Counter = collections.Counter()
        self.frames = self.skipped = self.cold = self.estimated = 0
        self.latency_max = 0.0

    def add(self, rec: dict) -> None:
        self.frames += 1
        self.skipped += rec["skipped"]
        self.status[rec["status"]] += 1
        if rec["status"] in ("warming_up", "bad_input"):
            return
        self.estimated += 1
        self.cold += not rec["warm"]
        lat = rec["latency_ms"]
        self.latency_max = max(self.latency_max, lat)
        self.hist[min(int(lat / self.LATENCY_BIN_MS), len(self.hist) - 1)] += 1

    def percentile(self, q: float) -> float | None:
        if self.estimated == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self.hist), q / 100 * self.estimated))
        return (k + 0.5) * self.LATENCY_BIN_MS

    def to_dict(self, received: int) -> dict:
        return {"sensor_lines": received, "frames": self.frames, "skipped": self.skipped, "status": dict(self.status),
                "latency_ms": {"median": self.percentile(50), "p99": self.percentile(99),
                               "max": self.latency_max if self.estimated else None},
                "cold_fraction": self.cold / self.estimated if self.estimated else None}


def run_bench(reader: BoardReader, estimator: FrameEstimator | None = None, journal=None, camera=None,
              schedule: Schedule | None = None, out=None, duration_s: float | None = None, stop=None,
              progress: bool = True) -> dict:
    """Run the bench until `duration_s` [s] has passed, `stop` is set or (KeyboardInterrupt) the user
    stops it: the board reader in a thread, every sample into `journal` (if given) and, with an
    `estimator`, frame by frame into `out` (a text stream: one JSON line per frame, flushed).
    camera: (source, CameraCalibration, n_markers, rate_hz or None) to track (in a process of its own)
    and journal too.
    Returns a summary: reader statistics, camera statistics, frame statistics (`FrameStats`)."""
    from .tracker import track_stream

    stop = stop or threading.Event()
    samples: queue.Queue = queue.Queue()
    cam_stats = {"frames": 0, "tracked": 0, "failed": 0, "last_error": ""}
    threads = []

    def board_loop():
        while not stop.is_set():
            for s in reader.poll():
                if journal is not None:
                    if s.stream == "sensor":
                        journal.append("sensor", s.t_s, s.t_host_s, s.values)
                    else:
                        journal.append("pressure", s.t_s, s.t_host_s, s.values[0])
                samples.put(s)

    def camera_loop(source, calib, n_markers, rate_hz):
        # tracking runs in a process of its own (spawned: no fork of a process holding JAX's threads);
        # monotonic clocks are system-wide, so its capture times are the host's
        ctx = multiprocessing.get_context("spawn")
        q, cam_stop = ctx.Queue(), ctx.Event()
        proc = ctx.Process(target=track_stream, args=(source, calib, n_markers, rate_hz, q, cam_stop),
                           name="camera", daemon=True)
        proc.start()
        try:
            while True:
                try:
                    msg = q.get(timeout=0.1)
                except queue.Empty:
                    if stop.is_set():
                        cam_stop.set()
                    if not proc.is_alive() and q.empty():
                        break
                    continue
                if msg[0] == "frame":
                    cam_stats["frames"] += 1
                    cam_stats["tracked"] += 1
                    if journal is not None:
                        journal.append("camera", *msg[1:])
                elif msg[0] == "failed":
                    cam_stats["frames"] += 1
                    cam_stats["failed"] += 1
                    cam_stats["last_error"] = msg[2]
                elif msg[0] == "error":
                    cam_stats["last_error"] = msg[1]
                else:  # "end"
                    break
                if stop.is_set():
                    cam_stop.set()
        finally:
            cam_stop.set()
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()

    threads.append(threading.Thread(target=board_loop, name="board", daemon=True))
    if camera is not None:
        threads.append(threading.Thread(target=camera_loop, args=camera, name="camera", daemon=True))
    for t in threads:
        t.start()
    stats, received, t_first, last = FrameStats(), 0, None, None
    t0, t_report = time.monotonic(), time.monotonic()
    try:
        while not stop.is_set() and (duration_s is None or time.monotonic() - t0 < duration_s):
            try:
                batch = [samples.get(timeout=0.1)]
            except queue.Empty:
                continue
            while True:  # everything that has arrived: the newest sensor line wins
                try:
                    batch.append(samples.get_nowait())
                except queue.Empty:
                    break
            sensor = [s for s in batch if s.stream == "sensor"]
            received += len(sensor)
            if estimator is None:
                continue
            for s in batch:  # every sample: the newest pressure, the regressor's whole window
                estimator.push(s)
            if not sensor:
                continue
            newest = sensor[-1]
            t_first = newest.t_s if t_first is None else t_first
            pad = schedule(newest.t_s - t_first) if schedule is not None else None
            rec = estimator.estimate(newest, pad)
            rec["latency_ms"] = 1e3 * (time.monotonic() - newest.t_host_s)
            rec["skipped"] = len(sensor) - 1
            stats.add(rec)
            last = rec
            if out is not None:
                out.write(json.dumps(rec) + "\n")
                out.flush()
            if progress and time.monotonic() - t_report > 1.0:
                t_report = time.monotonic()
                force = "-" if last["force_n"] is None else f"{last['force_n']:.3f} N"
                print(f"\r{received} lines, {stats.frames} frames ({stats.skipped} skipped), {last['status']}, "
                      f"latency median {stats.percentile(50) or float('nan'):.2f} ms, force {force}   ", end="",
                      file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=5.0)
        if progress:
            print(file=sys.stderr)
    summary = {"board": reader.stats.to_dict(), "camera": cam_stats if camera is not None else None,
               "journal": dict(journal.samples) if journal is not None else None}
    summary["frames"] = stats.to_dict(received)
    return summary
