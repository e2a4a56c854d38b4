"""The sensor board's firmware, emulated on a pseudo-terminal: a recording played out as the board sends it.

`BoardEmulator(recording, link)` opens a pseudo-terminal (`os.openpty`, raw mode) and keeps a
stable symlink `link` to its device name, as a udev rule gives a real board (a new pty gets a new
name, so a reader that reconnects must find it by the link). It plays the recording's sensor
stream as version-2 "S2" lines (`calibration.dataset.format_board_line`) and, for a device with
a chamber, its pressure stream as "P2" lines on the same port (one sentence per stream, each with
its own sequence counter), at the recording's real rate x `speed`, each line on the board's clock
(the stream's own `t`). `loop=True` plays it again and again (the board's clock and counters run on).

Faults (`Fault`, at a playback time on the recording's clock, in order):
- "garbage": `size` random bytes (no newline) before the next line, which they run into;
- "bad_checksum": the next sensor line with one digit changed and its CRC left as it was;
- "truncated": the next line cut after half its bytes, without its newline (the one after runs into it);
- "stall": nothing sent for `duration_s` [s host time]; the lines due meanwhile are never sent
  (the board's UART buffer overflows), their sequence numbers skipped;
- "unplug": the terminal closed and its link removed for `duration_s`, then a new one created and
  linked (lines due meanwhile are never sent);
- "clock_jump": the board's clock jumps by `size` seconds from then on;
- "saturated": the next sensor line reads full scale (2^`size` - 1 counts, `size` the ADC's bits) on
  its first segment, as an open sensor wire does: a well-formed line with a reading no estimate
  can come from.

A reader that does not keep up fills the terminal's buffer: lines that do not fit are dropped and
counted (`overflow`), as a board's full transmit buffer would. `log` holds (stream, seq, host
time [s, time.monotonic] when its write began) of every complete line sent, `events` (kind, host start,
host end) of every fault: the tests check the reader against them (`keep_log=False`: only the
counts `sent` of complete lines per stream, for a long soak).
"""
from __future__ import annotations

import dataclasses
import errno
import os
import threading
import time
import tty
from pathlib import Path

import numpy as np

from calibration.dataset import Recording, format_board_line

FAULT_KINDS = ("garbage", "bad_checksum", "truncated", "stall", "unplug", "clock_jump", "saturated")


@dataclasses.dataclass(frozen=True)
class Fault:
    """kind (FAULT_KINDS); at_s: playback time on the recording's clock [s]; duration_s: a stall's or
    unplug's length [s, host time]; size: garbage bytes, or a clock jump [s]."""

    kind: str
    at_s: float
    duration_s: float = 0.0
    size: float = 0.0

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r}: expected one of {', '.join(FAULT_KINDS)}")


def periodic_faults(duration_s: float, every_s: float, seed: int = 0, stall_s: float = 0.5,
                    unplug_s: float = 0.3) -> list[Fault]:
    """Faults every `every_s` [s of recording time] over `duration_s`, cycling through every kind."""
    rng = np.random.default_rng(seed)
    out, t = [], every_s
    while t < duration_s:
        kind = FAULT_KINDS[len(out) % len(FAULT_KINDS)]
        size = {"garbage": float(rng.integers(5, 200)), "clock_jump": float(rng.choice([-1.0, 1.0]) * rng.uniform(1, 5))}
        out.append(Fault(kind, t, {"stall": stall_s, "unplug": unplug_s}.get(kind, 0.0), size.get(kind, 0.0)))
        t += every_s
    return out


def _schedule(rec: Recording) -> list[tuple[float, str, np.ndarray]]:
    """(board time [s], stream, values) of every line, in time order."""
    rows = [(float(t), "sensor", c) for t, c in zip(rec["sensor"].t, rec["sensor"]["counts"])]
    if "pressure" in rec.streams:
        rows += [(float(t), "pressure", np.array([p])) for t, p in zip(rec["pressure"].t, rec["pressure"]["pressure_pa"])]
    rows.sort(key=lambda r: r[0])
    return rows


class BoardEmulator:
    """Plays `recording` on a pty linked at `link` (see the module docstring). speed: playback rate
    (10: 300 sensor lines/s); faults: Faults by playback time; loop: replay forever; seed: garbage."""

    def __init__(self, recording: Recording, link: str | Path, speed: float = 1.0, faults=(), loop: bool = False,
                 seed: int = 0, keep_log: bool = True):
        self.rows = _schedule(recording)
        self.duration = self.rows[-1][0] - self.rows[0][0] + 1.0 / recording["sensor"].rate_hz
        self.link, self.speed, self.loop = Path(link), float(speed), loop
        self.faults = sorted(faults, key=lambda f: f.at_s)
        self.keep_log = keep_log  # False: count the lines sent, keep no log (a long soak's memory stays flat)
        self.sent = {"sensor": 0, "pressure": 0}
        self.rng = np.random.default_rng(seed)
        self.log: list[tuple[str, int, float]] = []
        self.events: list[tuple[str, float, float]] = []
        self.overflow = 0
        self.sent_bytes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = None
        self.done = threading.Event()

    # ------------------------------------------------------------------ the terminal

    def _create(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no newline translation: the bytes as the board sends them
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        tmp.unlink(missing_ok=True)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link)  # atomic: a reader sees the old link or the new one

    def _destroy(self) -> None:
        self.link.unlink(missing_ok=True)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def _write(self, data: bytes) -> bool:
        """Write all of data, or none of it (a full buffer: the line is dropped, counted)."""
        try:
            n = os.write(self._master, data)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                self.overflow += 1
                return False
            raise
        self.sent_bytes += n
        if n < len(data):  # the buffer filled mid-line: the rest is lost, as from a full UART FIFO
            self.overflow += 1
            return False
        return True

    # ------------------------------------------------------------------ playback

    def start(self) -> "BoardEmulator":
        self._create()
        self._thread = threading.Thread(target=self._run, name="board-emulator", daemon=True)
        self._thread.start()
        return self

    def finish(self) -> None:
        """Stop playing; the terminal stays, so a reader can drain what was sent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def stop(self) -> None:
        """Stop playing and close the terminal (its link removed)."""
        self.finish()
        self._destroy()

    def __enter__(self) -> "BoardEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        t_host0 = time.monotonic() + 0.05
        seq = {"sensor": 0, "pressure": 0}
        jump, pending, faults = 0.0, None, list(self.faults)
        outage_end = -np.inf  # host time a stall or unplug ended: lines due before it were never sent
        rep, t_first = 0, self.rows[0][0]
        while not self._stop.is_set():
            for t_board, stream, values in self.rows:
                t_play = rep * self.duration + t_board - t_first  # playback time [s, recording clock]
                due = t_host0 + t_play / self.speed
                while faults and faults[0].at_s <= t_play:
                    f = faults.pop(0)
                    if f.kind in ("stall", "unplug"):
                        t0 = time.monotonic()
                        if f.kind == "unplug":
                            self._destroy()
                        self._stop.wait(f.duration_s)
                        if f.kind == "unplug":
                            self._create()
                        outage_end = time.monotonic()
                        self.events.append((f.kind, t0, outage_end))
                    elif f.kind == "clock_jump":
                        jump = max(jump + f.size, -t_first)
                        self.events.append((f.kind, time.monotonic(), time.monotonic()))
                    else:
                        pending = f
                wait = due - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    break
                if self._stop.is_set():
                    break
                k = seq[stream]
                seq[stream] += 1
                # due while the board was stalled or unplugged: never sent. A line that is merely late
                # (this thread descheduled on a busy host) is still sent: the board's clock never waits.
                if due < outage_end:
                    continue
                saturate = pending is not None and pending.kind == "saturated" and stream == "sensor"
                if saturate:
                    values = values.copy()
                    values[0] = 2 ** int(pending.size) - 1
                line = format_board_line(stream, k, t_board + rep * self.duration + jump, values).encode()
                complete = True
                if pending is not None:
                    if pending.kind == "garbage":
                        junk = self.rng.integers(0, 256, int(pending.size), dtype=np.uint8)
                        self._write(bytes(junk[junk != ord("\n")]))
                    elif pending.kind == "bad_checksum" and stream == "sensor":
                        i = line.index(b",", 3) + 1  # the first digit of t_us
                        line = line[:i] + bytes([ord("0") + (line[i] - ord("0") + 1) % 10]) + line[i + 1:]
                        complete = False
                    elif pending.kind == "truncated":
                        line = line[:len(line) // 2]
                        complete = False
                    if pending.kind not in ("bad_checksum", "saturated") or stream == "sensor":
                        self.events.append((pending.kind, time.monotonic(), time.monotonic()))
                        pending = None
                t_sent = time.monotonic()  # before the write: a reader that opened before this sees the line
                if self._write(line) and complete:
                    self.sent[stream] += 1
                    if self.keep_log:
                        self.log.append((stream, k, t_sent))
            rep += 1
            if not self.loop:
                break
        self.done.set()


def main(argv=None) -> None:
    """Play a recording on a pty until interrupted: python -m experiments.lab.board RECORDING LINK [--speed 10]."""
    import argparse

    from calibration.dataset import load_recording

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("recording", type=Path, help="a recording directory (e.g. datasets/finger_realistic/test)")
    ap.add_argument("link", type=Path, help="the stable symlink to the pty (e.g. /tmp/fem_jax_board)")
    ap.add_argument("--speed", type=float, default=1.0, help="playback rate (1: real time)")
    ap.add_argument("--loop", action="store_true", help="replay the recording forever")
    ap.add_argument("--faults-every", type=float, default=0.0, help="inject a fault every this many seconds (0: none)")
    a = ap.parse_args(argv)
    rec = load_recording(a.recording)
    faults = periodic_faults(24 * 3600.0, a.faults_every) if a.faults_every > 0 else ()  # a day of faults
    emu = BoardEmulator(rec, a.link, a.speed, faults, loop=a.loop, keep_log=False).start()
    print(f"board on {a.link} -> {os.readlink(a.link)} ({len(emu.rows)} lines, x{a.speed:g})", flush=True)
    try:
        emu.done.wait()
    except KeyboardInterrupt:
        pass
    emu.stop()
    print(f"sent {emu.sent} lines, {emu.overflow} dropped on a full buffer, {len(emu.events)} faults")


if __name__ == "__main__":
    main()
