"""The sensor board on a serial port: framing, checksums, gaps, clocks, stalls and reconnection.

`BoardReader(port)` opens the board by device path (e.g. /dev/ttyACM0, or the stable symlink a
udev rule gives it) or by any pyserial URL (`serial.serial_for_url`: "socket://host:port",
"rfc2217://...", "loop://"), and turns its byte stream into `Sample`s:

- lines are framed on "\\n" by the reader itself: a `read` with a timeout returns partial lines,
  which wait in the buffer until their newline arrives; only complete lines whose checksum holds
  become samples (version 1 and version 2 of the line format, `calibration.dataset.parse_board_line`);
- after garbage bytes or a truncated line (both run into the next line) the reader resynchronises
  on the last sentence start in the line ("S2,", "P2,", "S,"), so the good line behind the junk
  is kept, and counts what it skipped; malformed lines and checksum failures are counted apart;
- the version-2 sequence numbers give lost lines exactly (per sentence: sensor, pressure);
- every sample is timestamped on the host clock (`time.monotonic`, the read that completed it)
  next to the board's own clock; the reader fits host ~ offset + rate x board (`stats.offset_s`,
  `stats.drift_ppm`) and detects a jump of the board's clock (its time step disagrees with the
  sequence step by more than `JUMP_TOLERANCE_S`); `Sample.t_s` is the board clock made
  continuous across jumps, which is what a recording stores;
- no complete line within `stall_s` is a stall (counted once per silence); after
  `reconnect_after_s` of silence, or at once when the port reports an error (the device is gone:
  the path disappears, or "device reports readiness to read but returned no data"), the reader
  closes the port and reopens it every `retry_s` until it is back, without losing its
  statistics or its clock; a reconnection is counted and timed (`stats.reconnect_times`).

Nothing here sleeps longer than `timeout`, and nothing raises on bad input from the wire: the
board's faults are counted in `stats` (`BoardStats.to_dict()` for a report). Units: s, Pa, counts.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterator, NamedTuple

import numpy as np
import serial

from calibration.dataset import SerialFormatError, parse_board_line

__all__ = ["JUMP_TOLERANCE_S", "BoardReader", "BoardStats", "Sample"]

JUMP_TOLERANCE_S = 0.1
"""[s] a board time step that differs from (sequence step x sample interval) by more than this (or 5
intervals, if longer) is a jump of the board's clock, not jitter: the lab's clocks jitter by < 1 ms."""

_STARTS = (b"S2,", b"P2,", b"S,")  # sentence starts, to resynchronise on


class Sample(NamedTuple):
    """One board sample. stream: "sensor" or "pressure"; seq: the board's counter (None for a
    version-1 line); t_board_s: the board clock as sent [s]; t_s: the board clock made continuous
    across its jumps [s]; t_host_s: host monotonic clock when its line was complete [s];
    values: sensor (n_seg,) int64 counts, pressure (1,) [Pa]."""

    stream: str
    seq: int | None
    t_board_s: float
    t_s: float
    t_host_s: float
    values: np.ndarray


@dataclasses.dataclass
class BoardStats:
    """What the reader saw. lines: complete lines accepted (samples); malformed, bad_checksum:
    lines refused; resyncs: good lines recovered from behind garbage or a truncated line;
    skipped_bytes: bytes dropped in resynchronising (garbage, truncated lines, an over-long
    unterminated buffer); gaps / lost: runs of missing sequence numbers and the lines in them;
    board_restarts: sequence numbers that went backwards (the board rebooted); stalls: silences
    longer than stall_s; reconnects: the port reopened (reconnect_times: host time after each
    [s]); clock_jumps: jumps of the board's clock; offset_s: host - board clock at the newest
    sample [s]; drift_ppm: (host rate / board rate - 1) x 1e6 (a board played 10x fast reads
    -900000); last_error: the newest refused line's message."""

    lines: int = 0
    per_stream: dict = dataclasses.field(default_factory=dict)
    malformed: int = 0
    bad_checksum: int = 0
    resyncs: int = 0
    skipped_bytes: int = 0
    gaps: int = 0
    lost: int = 0
    board_restarts: int = 0
    stalls: int = 0
    reconnects: int = 0
    reconnect_times: list = dataclasses.field(default_factory=list)
    clock_jumps: int = 0
    offset_s: float = float("nan")
    drift_ppm: float = float("nan")
    last_error: str = ""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["reconnect_times"] = [round(t, 6) for t in self.reconnect_times]
        return d


@dataclasses.dataclass
class _StreamClock:
    """Per sentence: the last sequence number and board time, the sample interval it runs at
    (board seconds per sequence step, smoothed) and the shift that keeps t_s continuous."""

    seq: int | None = None
    t_board: float = 0.0
    interval: float = float("nan")
    shift: float = 0.0


class _HostFit:
    """Least-squares line host ~ a + b board over one clock segment, in O(1) memory (sums of
    centred values: no cancellation over hours)."""

    def __init__(self):
        self.n, self.x0, self.y0 = 0, 0.0, 0.0
        self.sx = self.sy = self.sxx = self.sxy = 0.0

    def add(self, x: float, y: float) -> None:
        if self.n == 0:
            self.x0, self.y0 = x, y
        x, y = x - self.x0, y - self.y0
        self.n += 1
        self.sx += x
        self.sy += y
        self.sxx += x * x
        self.sxy += x * y

    def offset_drift(self, x: float) -> tuple[float, float]:
        """(host - board at board time x [s], drift [ppm]); NaN drift before two distinct times."""
        if self.n == 0:
            return float("nan"), float("nan")
        var = self.sxx - self.sx * self.sx / self.n
        b = (self.sxy - self.sx * self.sy / self.n) / var if self.n > 1 and var > 1e-12 else float("nan")
        bb = 1.0 if not np.isfinite(b) else b
        a = self.sy / self.n - bb * self.sx / self.n
        return float(self.y0 + a + bb * (x - self.x0) - x), float((b - 1.0) * 1e6)


class BoardReader:
    """The board on `port` (a device path or a pyserial URL); see the module docstring.

    n_seg: sensor segments per line; baudrate [Bd] (ignored by ptys and sockets); timeout [s]:
    longest a `poll` waits for bytes; stall_s [s]: silence counted as a stall; reconnect_after_s
    [s]: silence after which the port is reopened; retry_s [s]: interval of reopening attempts
    while the port is gone. The port is opened by the first `poll`; a port that is not there yet
    counts as unplugged, and is retried.
    """

    def __init__(self, port: str, n_seg: int = 8, baudrate: int = 115200, timeout: float = 0.05,
                 stall_s: float = 1.0, reconnect_after_s: float = 3.0, retry_s: float = 0.05):
        self.port, self.n_seg, self.baudrate, self.timeout = str(port), int(n_seg), baudrate, timeout
        self.stall_s, self.reconnect_after_s, self.retry_s = stall_s, reconnect_after_s, retry_s
        self.stats = BoardStats()
        self._serial = None
        self._buf = b""
        self._clocks: dict[str, _StreamClock] = {}
        self._fit = _HostFit()
        self._last_line = time.monotonic()
        self._stalled = False
        self._next_try = 0.0
        self._ever_open = False
        self._max_line = 64 + 2 * 11 * self.n_seg + 32

    # -------------------------------------------------------------------- the port

    @property
    def connected(self) -> bool:
        return self._serial is not None

    def _open(self) -> bool:
        now = time.monotonic()
        if now < self._next_try:
            return False
        self._next_try = now + self.retry_s
        try:
            self._serial = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError):
            self._serial = None
            return False
        if self._ever_open:
            self.stats.reconnects += 1
            self.stats.reconnect_times.append(time.monotonic())
        self._ever_open = True
        self._last_line = time.monotonic()
        return True

    def _drop(self) -> None:
        """Close the port after an error or a long silence; a partial line in the buffer is lost."""
        if self._serial is not None:
            try:
                self._serial.close()
            except (serial.SerialException, OSError):
                pass
        self._serial = None
        self.stats.skipped_bytes += len(self._buf)
        self._buf = b""

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> "BoardReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------------- reading

    def poll(self, timeout: float | None = None) -> list[Sample]:
        """The samples of every line completed within `timeout` [s] (default: the reader's), in
        arrival order; [] while the port is gone (it is retried) or silent."""
        timeout = self.timeout if timeout is None else timeout
        if self._serial is None and not self._open():
            time.sleep(min(timeout, self.retry_s))
            return []
        try:
            if self._serial.timeout != timeout:  # a change reconfigures the port (tcsetattr): only when needed
                self._serial.timeout = timeout
            chunk = self._serial.read(max(1, self._serial.in_waiting))
        except (serial.SerialException, OSError, TypeError):  # the device is gone (pyserial may raise TypeError on a closed fd)
            self._drop()
            return []
        now = time.monotonic()
        out = self._feed(chunk, now) if chunk else []
        if out:
            self._last_line, self._stalled = now, False
        else:
            silent = now - self._last_line
            if silent > self.stall_s and not self._stalled:
                self.stats.stalls += 1
                self._stalled = True
            if silent > self.reconnect_after_s:
                self._drop()
        return out

    def samples(self, stop=None) -> Iterator[Sample]:
        """Every sample, as it arrives, until `stop` (a threading.Event or anything with is_set())
        is set."""
        while stop is None or not stop.is_set():
            yield from self.poll()

    def _feed(self, chunk: bytes, t_host: float) -> list[Sample]:
        self._buf += chunk
        *lines, self._buf = self._buf.split(b"\n")
        if len(self._buf) > self._max_line:  # no newline for longer than a line: junk, keep its last start
            k = max(self._buf.rfind(s) for s in _STARTS)
            keep = self._buf[k:] if k >= 0 and len(self._buf) - k <= self._max_line else b""
            self.stats.skipped_bytes += len(self._buf) - len(keep)
            self._buf = keep
        out = []
        for raw in lines:
            s = self._line(raw, t_host)
            if s is not None:
                out.append(s)
        return out

    def _line(self, raw: bytes, t_host: float) -> Sample | None:
        if not raw.strip():
            return None
        try:
            bl = parse_board_line(raw, self.n_seg)
        except SerialFormatError as e:
            bl = self._resync(raw)
            if bl is None:
                self.stats.bad_checksum += "bad checksum" in str(e)
                self.stats.malformed += "bad checksum" not in str(e)
                self.stats.skipped_bytes += len(raw) + 1
                self.stats.last_error = str(e)
                return None
        self.stats.lines += 1
        self.stats.per_stream[bl.kind] = self.stats.per_stream.get(bl.kind, 0) + 1
        t_s = self._clock(bl.kind, bl.seq, bl.t_s)
        if bl.kind == "sensor":
            self._fit.add(t_s, t_host)
            self.stats.offset_s, self.stats.drift_ppm = self._fit.offset_drift(t_s)
        return Sample(bl.kind, bl.seq, bl.t_s, t_s, t_host, bl.values)

    def _resync(self, raw: bytes):
        """The line behind garbage or a truncated line: parsed from the last sentence start, or None."""
        k = max(raw.rfind(s) for s in _STARTS)
        if k <= 0:
            return None
        try:
            bl = parse_board_line(raw[k:], self.n_seg)
        except SerialFormatError:
            return None
        self.stats.resyncs += 1
        self.stats.skipped_bytes += k
        return bl

    def _clock(self, stream: str, seq: int | None, t_board: float) -> float:
        """Count lost lines and board restarts from the sequence numbers; detect a jump of the
        board's clock; return the board time made continuous (t_s) [s]."""
        c = self._clocks.setdefault(stream, _StreamClock())
        if c.seq is None or seq is None:  # the first line, or version 1 (no counter: no gaps, no jumps)
            c.seq, c.t_board = seq, t_board
            return t_board + c.shift
        step, dt = seq - c.seq, t_board - c.t_board
        if step <= 0:  # the counter went back: the board restarted (its clock did too)
            self.stats.board_restarts += 1
            c.shift += (c.interval if np.isfinite(c.interval) else 0.0) + c.t_board - t_board
        else:
            if step > 1:
                self.stats.gaps += 1
                self.stats.lost += step - 1
            if not np.isfinite(c.interval):
                c.interval = dt / step
            expected = step * c.interval
            if abs(dt - expected) > max(JUMP_TOLERANCE_S, 5 * c.interval):
                if stream == "sensor":
                    self.stats.clock_jumps += 1
                c.shift += expected - dt
            elif step == 1 and dt > 0:
                c.interval += 0.05 * (dt - c.interval)  # follows the board's rate, ignores a single outlier
        c.seq, c.t_board = seq, t_board
        return t_board + c.shift
