"""A live recording's journal: append-only chunks on disk, and the step that makes it a dataset.

The dataset writer is atomic (`calibration.dataset.write_dataset` renames a finished directory),
so a recording in progress lives in a *journal* until it ends:

    <name>.journal/header.json          the device, session, protocol, board, camera calibration, rates
    <name>.journal/chunk_000001.npz     every sample appended since the previous chunk, per stream
    ...

A background thread writes a chunk every `flush_s` (1 s): each through a temporary file, fsynced,
renamed into place, the directory fsynced, so a chunk on disk is always whole and a crash (even
SIGKILL) loses at most the samples of the last `flush_s`. `finish` (or `recover`, for a journal a
crash left behind) turns the journal into a dataset: it never overwrites one; `recover` leaves the
journal as it is, `finish` removes it once the dataset is written and read back, unless a piece
of it had to be dropped.

Clocks (datasets/README.md): the sensor and pressure streams keep the board's clock (made
continuous across its jumps by the reader), the camera the host's capture clock; each is zeroed
at the recording's start. Start and end are where every stream has begun and none has ended yet.
A gap longer than `MAX_GAP_INTERVALS` sample intervals in any stream (a stall, an unplug) is
never interpolated across: the recording is split there into sessions `<session>`,
`<session>.2`, ...; a piece shorter than `MIN_PIECE_S` is left out (and the journal kept).

Stream fields in the journal: sensor t [s board], t_host [s], counts; pressure t, t_host,
pressure_pa [Pa]; camera t_host [s], markers_px (n_markers, 2), base_px (2,) [px].
"""
from __future__ import annotations

import io
import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from calibration import dataset as ds
from fem_jax.files import atomic_write, write_json

__all__ = ["JOURNAL_FORMAT", "MIN_PIECE_S", "Journal", "JournalError", "journal_pieces", "recover"]

JOURNAL_FORMAT = "fem_jax.journal/1"
MIN_PIECE_S = 2.0  # [s] a piece of a split recording shorter than this is too short to calibrate on
_FIELDS = {"sensor": ("t", "t_host", "counts"), "pressure": ("t", "t_host", "pressure_pa"),
           "camera": ("t_host", "markers_px", "base_px")}
_HEADER_KEYS = ("format", "device", "session", "protocol", "board", "camera", "rates", "description")


class JournalError(ValueError):
    """A journal that cannot be made into a dataset; the message names the file and the problem."""


class Journal:
    """An append-only journal at `path` (created; FileExistsError if it exists: a journal is never
    reused). device: the device id; session, protocol ("hand" or "sweep": an arm session needs a
    force-torque stream this bench has no reader for); board: the board's settings (vcc_v,
    r_ref_ohm, adc_bits, rate_hz, divider); camera: the camera calibration dict of camera.json;
    rates: stream -> nominal rate [Hz] ("sensor", "camera", and "pressure" for a device with a
    chamber); flush_s: chunk interval [s]. Thread-safe: the board and the camera append from
    their own threads."""

    def __init__(self, path, device: str, session: str, protocol: str, board: dict, camera: dict, rates: dict,
                 description: str = "", flush_s: float = 1.0):
        self.path = Path(path)
        if protocol not in ("hand", "sweep"):
            raise JournalError(f"{self.path}: protocol {protocol!r}: a live recording is 'hand' or 'sweep' (an "
                               f"'arm' session needs a force-torque stream, which this bench has no reader for)")
        if not set(rates) <= set(_FIELDS) or "sensor" not in rates:
            raise JournalError(f"{self.path}: rates for {sorted(rates)}: expected 'sensor' and any of 'camera', "
                               f"'pressure'")
        self.path.mkdir(parents=True, exist_ok=False)
        self.header = {"format": JOURNAL_FORMAT, "device": device, "session": session, "protocol": protocol,
                       "board": dict(board), "camera": camera, "rates": {k: float(v) for k, v in rates.items()},
                       "description": description, "t_host_start": time.monotonic()}
        write_json(self.path / "header.json", self.header)
        self.flush_s = flush_s
        self._lock = threading.Lock()
        self._rows: dict[str, list] = {s: [] for s in rates}
        self._chunks = 0
        self.samples = {s: 0 for s in rates}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flusher, name="journal-flush", daemon=True)
        self._thread.start()

    def append(self, stream: str, *values) -> None:
        """One sample of `stream`, its fields in the order of the module docstring."""
        with self._lock:
            self._rows[stream].append(values)
            self.samples[stream] += 1

    def flush(self) -> None:
        """Write what was appended since the last chunk (nothing if nothing was)."""
        with self._lock:
            rows, self._rows = self._rows, {s: [] for s in self._rows}
            if not any(rows.values()):
                return
            self._chunks += 1
            k = self._chunks
        arrays = {f"{s}/{f}": np.array([r[i] for r in rs]) for s, rs in rows.items() if rs
                  for i, f in enumerate(_FIELDS[s])}
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write(self.path / f"chunk_{k:06d}.npz", buf.getvalue())

    def _flusher(self) -> None:
        while not self._stop.wait(self.flush_s):
            self.flush()

    def close(self) -> None:
        """Stop the flusher and write the last chunk."""
        self._stop.set()
        self._thread.join()
        self.flush()

    def finish(self, out) -> tuple[list[Path], dict]:
        """Close the journal and write it as the dataset `out` (see `recover`); the journal is
        removed when no piece of it was dropped (only the edges before every stream began and after
        the first one ended are left out), else kept."""
        self.close()
        paths, report = recover(self.path, out)
        if report["pieces_dropped"] == 0:
            shutil.rmtree(self.path)
        return paths, report


def _read_journal(path: Path) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    head = path / "header.json"
    try:
        header = json.loads(head.read_text())
    except FileNotFoundError:
        raise JournalError(f"{head}: missing: {path} is not a journal") from None
    except (OSError, ValueError) as e:
        raise JournalError(f"{head}: unreadable ({e})") from None
    missing = [k for k in _HEADER_KEYS if k not in header]
    if missing or header.get("format") != JOURNAL_FORMAT:
        raise JournalError(f"{head}: not a {JOURNAL_FORMAT} header (format {header.get('format')!r}, missing "
                           f"{missing})")
    parts: dict[str, dict[str, list]] = {s: {f: [] for f in _FIELDS[s]} for s in header["rates"]}
    for chunk in sorted(path.glob("chunk_*.npz")):
        try:
            with np.load(chunk, allow_pickle=False) as z:
                for key in z.files:
                    s, f = key.split("/")
                    parts[s][f].append(z[key])
        except Exception as e:  # a chunk is renamed into place whole: this is a damaged disk, never skipped silently
            raise JournalError(f"{chunk}: unreadable chunk ({type(e).__name__}: {e}); move it away to recover "
                               f"the rest") from None
    streams = {}
    for s, fields in parts.items():
        if not fields[_FIELDS[s][0]]:
            raise JournalError(f"{path}: no '{s}' samples were journalled: nothing to make a recording of")
        streams[s] = {f: np.concatenate(v) for f, v in fields.items()}
    return header, streams


def _board_to_host(streams: dict) -> tuple[float, float]:
    """(a, b): host ~ a + b board clock, least squares over the sensor samples."""
    t, h = streams["sensor"]["t"], streams["sensor"]["t_host"]
    if len(t) < 2 or np.ptp(t) <= 0:
        return float(np.mean(h - t)), 1.0
    b, a = np.polyfit(t - t[0], h, 1)
    return float(a - b * t[0]), float(b)


def _host_times(streams: dict, a: float, b: float) -> dict[str, np.ndarray]:
    """Each sample's time on the host clock [s]: the camera's capture time; a board sample's
    board time through the fitted clock (smoother than its arrival time, which has the link's jitter)."""
    return {s: (v["t_host"] if s == "camera" else a + b * v["t"]) for s, v in streams.items()}


def journal_pieces(header: dict, streams: dict) -> tuple[list[tuple[float, float]], int]:
    """([start, end] host-time intervals [s] of the recording, pieces dropped): from the moment
    every stream has begun to the moment the first one ends, cut at every gap longer than
    MAX_GAP_INTERVALS sample intervals of any stream; a piece shorter than MIN_PIECE_S is dropped."""
    host = _host_times(streams, *_board_to_host(streams))
    start = max(h[0] for h in host.values())
    end = min(h[-1] for h in host.values())
    cuts = []
    for s, h in host.items():
        limit = ds.MAX_GAP_INTERVALS / header["rates"][s]
        clock = h if s == "camera" else streams[s]["t"]
        cuts += [(h[i], h[i + 1]) for i in np.flatnonzero(np.diff(clock) > limit)]
    pieces, t0 = [], start
    for g0, g1 in sorted(cuts):
        if g0 > t0:
            pieces.append((t0, min(g0, end)))
        t0 = max(t0, g1)
    if t0 < end:
        pieces.append((t0, end))
    kept = [(p, q) for p, q in pieces if q - p >= MIN_PIECE_S]
    return kept, len(pieces) - len(kept)


def _piece(header: dict, streams: dict, host: dict, t0: float, t1: float, a: float, b: float,
           session: str) -> tuple[dict, dict]:
    """(meta, streams) of the recording between host times t0 and t1 [s]."""
    out = {}
    for s, v in streams.items():
        keep = (host[s] >= t0) & (host[s] <= t1)
        # the board's clock keeps its own rate, zeroed where the host clock reads t0
        t = host[s][keep] - t0 if s == "camera" else v["t"][keep] - (t0 - a) / b
        fields = [f for f in _FIELDS[s] if f not in ("t", "t_host")]
        out[s] = {"t": np.asarray(t, np.float64), **{f: v[f][keep] for f in fields}}
    rates = header["rates"]
    meta = {"device": header["device"], "session": session, "protocol": header["protocol"], "duration_s": t1 - t0,
            "streams": {s: ds.stream_meta(s, rates[s]) for s in out}, "board": header["board"], "contacts": [],
            "pressure_nominal_pa": None, "format": ds.RECORDING_FORMAT}
    return meta, out


def recover(journal, out) -> tuple[list[Path], dict]:
    """Make the journal at `journal` into the dataset `out`, one recording per piece (see
    `journal_pieces`), atomically and never over an existing `out` (FileExistsError); the journal
    is left as it is. Returns (the recordings' paths, a report: samples journalled and written
    per stream, pieces written and dropped). JournalError when it cannot be made into a valid
    dataset, naming the file or the stream."""
    journal, out = Path(journal), Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: exists; a recording is never overwritten: give another name")
    header, streams = _read_journal(journal)
    needed = ds.expected_streams(header["protocol"], "pressure" in streams)
    if set(streams) != set(needed) or header["camera"] is None:
        raise JournalError(f"{journal}: journalled {', '.join(sorted(streams))} (camera calibration "
                           f"{'given' if header['camera'] else 'none'}); a {header['protocol']!r} dataset needs "
                           f"{', '.join(needed)} and a camera calibration")
    pieces, dropped = journal_pieces(header, streams)
    if not pieces:
        raise JournalError(f"{journal}: no stretch of >= {MIN_PIECE_S:g} s in which every stream "
                           f"({', '.join(streams)}) has samples without a gap")
    a, b = _board_to_host(streams)
    host = _host_times(streams, a, b)
    names = [header["session"]] + [f"{header['session']}.{k}" for k in range(2, len(pieces) + 1)]
    recs = {n: _piece(header, streams, host, t0, t1, a, b, n) for n, (t0, t1) in zip(names, pieces)}
    try:
        ds.write_dataset(out, {"device": header["device"], "description": header["description"] or
                               f"live recording of {header['device']!r} ({header['session']})"}, header["camera"], recs)
    except ds.DatasetError as e:
        raise JournalError(f"{journal}: its recording does not make a valid dataset: {e}") from e
    report = {"journalled": {s: int(len(h)) for s, h in host.items()},
              "written": {s: int(sum(len(r[1][s]["t"]) for r in recs.values())) for s in streams},
              "pieces": len(pieces), "pieces_dropped": dropped,
              "duration_s": [round(t1 - t0, 3) for t0, t1 in pieces]}
    return [out / n for n in names], report
