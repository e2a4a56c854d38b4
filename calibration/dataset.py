"""On-disk format of the lab's recordings: schema, atomic writer, validating loader, serial line format.

The format is documented in `datasets/README.md` (schema table, units, error policy); this module is
its reference implementation. In short:

- a *dataset* is a directory with `dataset.json`, `camera.json` (camera calibration) and one
  subdirectory per *recording* (session: "train", "val", "test", "sweep", ...);
- a *recording* is a directory with `meta.json` and one `.npz` per instrument stream (`sensor`,
  `camera`, `force`, `pressure`), each with its own clock `t` [s];
- `truth.json`, if the lab left one in the dataset directory, is the lab's ground truth. Nothing here
  ever opens it or lists the directory it sits in: calibration must not see how its data were made.

The writer validates exactly as the loader does, writes into a temporary sibling directory and
renames it into place, and never overwrites: what is on disk is always a complete, valid recording.
Every problem is a `DatasetError` naming the file, the field and what is wrong with it. Beyond
types and shapes, values must be physically plausible (`PLAUSIBLE`, `CLOCK_TOLERANCE_S`,
`MAX_GAP_INTERVALS`, `PIXEL_MARGIN`; the table in datasets/README.md): a recording in the wrong unit
or with a broken clock is refused, never turned into a confident wrong answer downstream.

All quantities in SI units (s, Ω, V, N, Pa, Hz, m); camera coordinates in pixels, ADC readings in counts.
"""

from __future__ import annotations

import binascii
import dataclasses
import errno
import io
import json
import math
import os
import re
import secrets
import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

__all__ = [
    "CAMERA_FILE", "CLOCK_TOLERANCE_S", "DATASET_FORMAT", "MAX_GAP_INTERVALS", "PIXEL_MARGIN", "PLAUSIBLE",
    "PROTOCOLS", "RECORDING_FORMAT", "TRUTH_FILE", "UNITS",
    "Dataset", "DatasetError", "Recording", "SerialFormatError", "Stream",
    "BoardLine", "LINE_KINDS", "crc16", "expected_streams", "format_board_line", "format_sensor_line", "load_dataset",
    "load_recording", "parse_board_line", "parse_sensor_line", "resistance_ohm", "stream_meta", "write_dataset", "write_recording",
]

DATASET_FORMAT = "fem_jax.dataset/2"
RECORDING_FORMAT = "fem_jax.recording/2"
# version 1 named the device as "rig" ("strip" or "finger"); it is read as version 2's "device"
_VERSION_1 = {DATASET_FORMAT: "fem_jax.dataset/1", RECORDING_FORMAT: "fem_jax.recording/1"}
CAMERA_FILE = "camera.json"
TRUTH_FILE = "truth.json"  # the lab's ground truth: never opened, never listed by the loader
PROTOCOLS = ("hand", "arm", "sweep")


class DatasetError(ValueError):
    """A dataset file is missing or invalid; the message names the file, the field and the problem."""


class SerialFormatError(DatasetError):
    """A line from the sensor board's serial port is malformed (syntax, field count, checksum)."""


CLOCK_TOLERANCE_S = 1.0
"""[s] every stream's clock is zeroed at the recording's start: its first sample lies within this of
t = 0 and its last within this of `duration_s` (the lab's latencies are 3-50 ms; a drift of 100 ppm
over a 15-min recording is 0.09 s). An unzeroed or shifted clock would put every frame elsewhere."""

MAX_GAP_INTERVALS = 10
"""No interval between consecutive samples may exceed this many nominal intervals 1/rate_hz (up to 9
dropped samples in a row: 0.33 s at 30 Hz, 0.1 s at 100 Hz). A longer gap is a clock jump or lost
data, which alignment would interpolate across: split the recording there instead."""

PIXEL_MARGIN = 0.5
"""Marker pixels lie within the image widened by this fraction of its size on each side (x in
[-m w, (1 + m) w], y in [-m h, (1 + m) h]): undistorted or sub-pixel coordinates may leave the frame
a little, a tracked marker cannot be far outside it."""

PLAUSIBLE: dict[str, tuple[float, float, str]] = {
    "px": (-1e5, 1e5, "no camera has 100,000 pixels across"),
    "N": (-1e3, 1e3, "1 kN crushes any soft robot on a bench"),
    "Pa": (-110e3, 1e6, "gauge: below -110 kPa is beyond vacuum on Earth, above 1 MPa no elastomer chamber "
                        "holds"),
}
"""unit → (low, high, why): the range any value in that unit must lie in, on any plausible soft-robot
bench (deliberately generous: it catches wrong units and scales, not unusual experiments). Marker
pixels are also checked against the camera's image (`PIXEL_MARGIN`) when a dataset is loaded; ADC
counts against the board's range (1 … cmax − 1)."""

_FLOAT_BYTES = (4, 8)  # float32, float64 (either byte order); float16 has 11 bits: 0.25 px at 500 px


@dataclasses.dataclass(frozen=True)
class _Field:
    unit: str
    kind: str  # "time" (float64), "float" (float32/float64, loaded as float64), "count" (any integer dtype)
    shape: tuple[str | int, ...]  # symbols are bound per stream; "n" is the number of samples


_T = _Field("s", "time", ("n",))
_SCHEMA: dict[str, dict[str, _Field]] = {
    "sensor": {"t": _T, "counts": _Field("count", "count", ("n", "n_seg"))},
    "camera": {"t": _T, "markers_px": _Field("px", "float", ("n", "n_markers", 2)),
               "base_px": _Field("px", "float", ("n", 2))},
    "force": {"t": _T, "force_n": _Field("N", "float", ("n",))},
    "pressure": {"t": _T, "pressure_pa": _Field("Pa", "float", ("n",))},
}
UNITS: dict[str, dict[str, str]] = {s: {f: d.unit for f, d in fs.items()} for s, fs in _SCHEMA.items()}
"""stream → field → the unit string that meta.json must declare for it (exact match)."""

_META_KEYS = ("format", "device", "session", "protocol", "duration_s", "streams", "board", "contacts",
              "pressure_nominal_pa")
_BOARD_KEYS = ("vcc_v", "r_ref_ohm", "adc_bits", "rate_hz", "divider")
_DATASET_KEYS = ("format", "device", "description", "recordings", "camera")
_CAMERA_SHAPES = {"K": (3, 3), "dist": (5,), "R": (3, 3), "t": (3,), "image_size": (2,)}
# no leading dot: rules out ".", "..", hidden files and the writer's own ".*.partial" directories
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", re.ASCII)


# ----------------------------------------------------------------------------------------- containers


@dataclasses.dataclass(frozen=True, eq=False)
class Stream:
    """One instrument's samples on its own clock (clocks of different streams are not synchronised).

    t: (n,) float64 [s], strictly increasing. fields: name → array whose first axis is n (see UNITS
    and datasets/README.md for shapes). units: field → unit string, `t` included. rate_hz: nominal
    sampling rate [Hz]. Arrays are read-only; `stream["t"]` and `stream["counts"]` index both.
    """

    t: np.ndarray
    fields: dict[str, np.ndarray]
    units: dict[str, str]
    rate_hz: float

    def __getitem__(self, field: str) -> np.ndarray:
        return self.t if field == "t" else self.fields[field]

    def __len__(self) -> int:
        return len(self.t)


@dataclasses.dataclass(frozen=True, eq=False)
class Recording:
    """One session: `meta` is the parsed meta.json, `streams` maps stream name → Stream.

    Treat `meta` as read-only. `recording["sensor"]` is `recording.streams["sensor"]`.
    """

    path: Path
    meta: dict[str, Any]
    streams: dict[str, Stream]

    def __getitem__(self, stream: str) -> Stream:
        return self.streams[stream]

    @property
    def device(self) -> str:
        """The id of the device recorded (a fem_jax.devices file's `id`)."""
        return self.meta["device"]

    @property
    def session(self) -> str:
        return self.meta["session"]

    @property
    def protocol(self) -> str:
        return self.meta["protocol"]

    @property
    def board(self) -> dict[str, Any]:
        """The sensor board: vcc_v [V], r_ref_ohm [Ω], adc_bits, rate_hz [Hz], divider."""
        return self.meta["board"]

    @property
    def n_seg(self) -> int:
        return self.streams["sensor"].fields["counts"].shape[1]

    @property
    def n_markers(self) -> int:
        return self.streams["camera"].fields["markers_px"].shape[1]

    @property
    def resistance_ohm(self) -> np.ndarray:
        """(n_sensor, n_seg) segment resistances [Ω] on the sensor stream's clock `self["sensor"].t`."""
        return resistance_ohm(self.streams["sensor"].fields["counts"], self.board)


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """A device's recordings: `device` its id, `camera` the parsed camera.json (K, dist, R, t,
    image_size and whatever else the lab's calibration put there), `recordings` maps session →
    Recording."""

    path: Path
    device: str
    description: str
    camera: dict[str, Any]
    recordings: dict[str, Recording]

    def __getitem__(self, session: str) -> Recording:
        return self.recordings[session]


# ------------------------------------------------------------------------------------ small checkers


def _error(file: Path | str, field: str | None, problem: str) -> DatasetError:
    return DatasetError(f"{file}: {problem}" if field is None else f"{file}: '{field}': {problem}")


def _require_keys(obj: Any, keys: tuple[str, ...], file: Path, field: str | None = None) -> None:
    if not isinstance(obj, dict):
        raise _error(file, field, f"expected a JSON object, got {type(obj).__name__}")
    for key in keys:
        if key not in obj:
            raise _error(file, key if field is None else f"{field}.{key}", "missing key")


def _number(value: Any, file: Path, field: str, *, positive: bool = False, integer: bool = False) -> float:
    # bool is an int subclass in Python; true/false for a number is a mistake, not 1/0
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise _error(file, field, f"expected {'an integer' if integer else 'a number'}, got {value!r}")
    if not math.isfinite(value) or (positive and value <= 0):
        raise _error(file, field, f"expected a {'positive ' if positive else ''}finite number, got {value!r}")
    return value


def _choice(value: Any, allowed: tuple[str, ...], file: Path, field: str) -> str:
    if value not in allowed:
        raise _error(file, field, f"expected one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def _name(value: Any, file: Path, field: str) -> str:
    if not isinstance(value, str) or not _NAME.fullmatch(value) or value == TRUTH_FILE:
        raise _error(file, field, f"expected a plain name ([A-Za-z0-9_.-], not starting with '.'), got {value!r}")
    return value


def _relative_path(value: Any, file: Path, field: str) -> PurePosixPath:
    """A relative path inside the dataset directory: '/'-separated plain names, never truth.json."""
    if not isinstance(value, str) or not value:
        raise _error(file, field, f"expected a relative path, got {value!r}")
    for part in value.split("/"):
        _name(part, file, field)
    return PurePosixPath(value)


def _check_format(value: Any, expected: str, file: Path) -> None:
    if value not in (expected, _VERSION_1[expected]):
        raise _error(file, "format", f"unsupported format tag {value!r} (this loader reads {expected!r} "
                     f"and {_VERSION_1[expected]!r})")


def _upgraded(meta: Any, expected: str) -> Any:
    """A version-1 meta (its device under "rig") as version 2 reads it; anything else unchanged."""
    if isinstance(meta, dict) and meta.get("format") == _VERSION_1[expected] and "rig" in meta:
        meta = {("device" if k == "rig" else k): v for k, v in meta.items()}
    return meta


def _first_index(bad: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(bad)[0])


# --------------------------------------------------------------------------------------- the ADC board


def _check_board(board: Any, file: Path, field: str = "board") -> int:
    """Validate a sensor-board dict and return its full-scale count cmax = 2^adc_bits − 1."""
    _require_keys(board, _BOARD_KEYS, file, field)
    _number(board["vcc_v"], file, f"{field}.vcc_v", positive=True)
    _number(board["r_ref_ohm"], file, f"{field}.r_ref_ohm", positive=True)
    bits = _number(board["adc_bits"], file, f"{field}.adc_bits", integer=True)
    if not 1 <= bits <= 32:
        raise _error(file, f"{field}.adc_bits", f"expected 1 to 32 bits, got {bits}")
    _number(board["rate_hz"], file, f"{field}.rate_hz", positive=True)
    _choice(board["divider"], ("sensor_low",), file, f"{field}.divider")
    return 2 ** bits - 1


def _check_counts(counts: np.ndarray, cmax: int, file: Path | str, field: str) -> None:
    """Counts outside [0, cmax] are impossible; 0 and cmax are the divider at a rail, where the
    resistance is unbounded (short or open segment, or R_ref badly chosen): both are errors.

    Checked on the stored integer dtype, before any conversion, so the message shows the value on
    disk (a uint64 above 2^63 is not shown as the negative int64 it would wrap to)."""
    for bad, what in (((counts < 0) | (counts > cmax), f"count out of ADC range [0, {cmax}]"),
                      ((counts == 0) | (counts == cmax), f"saturated ADC count (0 or {cmax}: divider at a rail)")):
        if bad.any():
            idx = _first_index(bad)
            where = f"frame {idx[0]}, segment {idx[1]}" if len(idx) == 2 else f"index {idx}"
            value = int(counts[idx])
            bits = counts.dtype.itemsize * 8
            hint = ""
            if counts.dtype.kind == "u" and value >= 2 ** (bits - 1):  # a negative number cast to unsigned?
                hint = f" ({counts.dtype}; {value - 2 ** bits} wrapped to unsigned?)"
            raise _error(file, field, f"{what} at {where}: got {value}{hint}")


def resistance_ohm(counts: Any, board: Mapping[str, Any], invalid: str = "raise") -> np.ndarray:
    """Segment resistances [Ω] from ADC counts: the inverse of the board's voltage divider.

    counts: integer array, any shape (typically (n, n_seg)). board: {"vcc_v", "r_ref_ohm",
    "adc_bits", "rate_hz", "divider": "sensor_low"}. With the segment R on the low side,
    V = Vcc·R/(R + R_ref) and c = round(V/Vcc·cmax), cmax = 2^adc_bits − 1, so R = R_ref·c/(cmax − c)
    (ratiometric: Vcc cancels). Saturated (0 or cmax) or out-of-range counts raise DatasetError, or
    with invalid="nan" (a live stream, where one bad sample must not stop the loop) read NaN.
    """
    cmax = _check_board(dict(board), Path("<board>"))
    counts = np.asarray(counts)
    if counts.dtype.kind not in "iu":
        raise _error("<counts>", None, f"expected integer ADC counts, got dtype {counts.dtype}")
    if invalid != "nan":
        _check_counts(counts, cmax, "<counts>", "counts")  # on the stored dtype: the message shows the value given
    ok = (counts > 0) & (counts < cmax)  # before the cast: a wrapped uint64 would turn negative
    counts = counts.astype(np.int64)  # unsigned cmax − c would wrap
    return np.where(ok, board["r_ref_ohm"] * counts / np.where(ok, cmax - counts, 1), np.nan)


# ------------------------------------------------------------------------------------ recording meta


def expected_streams(protocol: str, pressure: bool) -> tuple[str, ...]:
    """The streams a recording of this protocol has, no more, no fewer (sorted); pressure: the
    device has a chamber pressure (then every recording of it has the stream)."""
    streams = {"sensor", "camera"} | ({"pressure"} if pressure else set())
    return tuple(sorted(streams | ({"force"} if protocol == "arm" else set())))


def stream_meta(name: str, rate_hz: float, file: str | None = None) -> dict[str, Any]:
    """The meta.json entry for stream `name` in the schema's units: {"file", "rate_hz", "units"}."""
    return {"file": file or f"{name}.npz", "rate_hz": float(rate_hz), "units": dict(UNITS[name])}


def _check_recording_meta(meta: Any, file: Path) -> None:
    """Validate a parsed meta.json (types, tags, the stream set for the protocol, units)."""
    _require_keys(meta, _META_KEYS, file)
    _check_format(meta["format"], RECORDING_FORMAT, file)
    device = _name(meta["device"], file, "device")
    _name(meta["session"], file, "session")
    protocol = _choice(meta["protocol"], PROTOCOLS, file, "protocol")
    duration = _number(meta["duration_s"], file, "duration_s", positive=True)

    streams = meta["streams"]
    if not isinstance(streams, dict):
        raise _error(file, "streams", "expected a JSON object")
    expected = expected_streams(protocol, "pressure" in streams)
    kind = f"{'an' if protocol[0] in 'aeiou' else 'a'} {protocol!r} recording has {', '.join(expected)}"
    for name in expected:
        if name not in streams:
            raise _error(file, "streams", f"missing required stream '{name}' ({kind})")
    for name in streams:
        if name not in expected:
            raise _error(file, "streams", f"unexpected stream '{name}' ({kind})")
    files = set()
    for name, smeta in streams.items():
        where = f"streams.{name}"
        _require_keys(smeta, ("file", "rate_hz", "units"), file, where)
        fname = _name(smeta["file"], file, f"{where}.file")
        if not fname.endswith(".npz") or fname in files:
            raise _error(file, f"{where}.file", f"expected a distinct '.npz' file name, got {fname!r}")
        files.add(fname)
        _number(smeta["rate_hz"], file, f"{where}.rate_hz", positive=True)
        units = smeta["units"]
        if not isinstance(units, dict):
            raise _error(file, f"{where}.units", "expected a JSON object")
        for field, unit in UNITS[name].items():
            if field not in units:
                raise _error(file, f"{where}.units.{field}", f"missing unit (expected {unit!r})")
            if units[field] != unit:
                raise _error(file, f"{where}.units.{field}", f"wrong unit: expected {unit!r}, got {units[field]!r}")
        for field in units:
            if field not in UNITS[name]:
                raise _error(file, f"{where}.units.{field}",
                             f"unknown field (stream '{name}' has {', '.join(UNITS[name])})")

    _check_board(meta["board"], file)
    # the board's own setting and the stream's nominal rate are the same number, written twice
    if not math.isclose(meta["board"]["rate_hz"], streams["sensor"]["rate_hz"], rel_tol=1e-9):
        raise _error(file, "board.rate_hz", f"{meta['board']['rate_hz']} Hz differs from "
                     f"streams.sensor.rate_hz = {streams['sensor']['rate_hz']} Hz")

    contacts = meta["contacts"]
    if not isinstance(contacts, list):
        raise _error(file, "contacts", "expected a list")
    if protocol == "arm" and not contacts:
        raise _error(file, "contacts", "an arm recording lists the arm's contacts; got []")
    if protocol != "arm" and contacts:
        raise _error(file, "contacts", f"only arm recordings have contacts; this one is '{protocol}'")
    t_free = 0.0  # one arm: contacts are ordered and do not overlap, on the recording's clock [0, duration_s]
    for i, c in enumerate(contacts):
        where = f"contacts[{i}]"
        _require_keys(c, ("t_start", "t_end", "pad_x_m"), file, where)
        t0 = _number(c["t_start"], file, f"{where}.t_start")
        t1 = _number(c["t_end"], file, f"{where}.t_end")
        _number(c["pad_x_m"], file, f"{where}.pad_x_m")
        if not t_free <= t0 < t1 <= duration:
            raise _error(file, where, f"expected {t_free} <= t_start < t_end <= duration_s = {duration} "
                         f"(ordered, non-overlapping), got [{t0}, {t1}]")
        t_free = t1

    p = meta["pressure_nominal_pa"]
    if "pressure" not in streams and p is not None:
        raise _error(file, "pressure_nominal_pa", f"device {device!r} records no pressure stream: expected null, "
                     f"got {p!r}")
    if p is not None:
        _number(p, file, "pressure_nominal_pa")


# --------------------------------------------------------------------------------------------- streams


def _check_stream(name: str, arrays: Mapping[str, Any], smeta: Mapping[str, Any], file: Path,
                  cmax: int) -> Stream:
    """Validate one stream's arrays against the schema; return it with canonical dtypes, read-only."""
    schema = _SCHEMA[name]
    for field in schema:
        if field not in arrays:
            raise _error(file, field, f"missing field (file has: {', '.join(arrays) or 'nothing'})")
    for field in arrays:
        if field not in schema:
            raise _error(file, field, f"unexpected field (stream '{name}' has {', '.join(schema)})")

    t = np.asarray(arrays["t"])
    if t.dtype != np.float64:  # float32 seconds lose the microseconds after a few minutes
        raise _error(file, "t", f"expected dtype float64, got {t.dtype}")
    if t.ndim != 1 or len(t) < 2:
        raise _error(file, "t", f"expected shape (n,) with n >= 2, got {t.shape}")
    _check_finite(t, file, "t")
    step = np.diff(t)
    if not (step > 0).all():
        i = int(np.argmax(~(step > 0))) + 1
        raise _error(file, "t", f"time not strictly increasing at index {i}: "
                     f"t[{i}] = {float(t[i])!r} s <= t[{i - 1}] = {float(t[i - 1])!r} s")
    rate = smeta["rate_hz"]
    # a factor-2 band tolerates jitter and dropped frames, and catches t in ms or in frames
    if not 0.5 < float(np.median(step)) * rate < 2.0:
        raise _error(file, "t", f"median sample interval {np.median(step):.6g} s does not match "
                     f"rate_hz = {rate} (expected ~{1 / rate:.6g} s): is t in seconds?")
    # ... but the median hides a single jump: every interval is checked
    gap = step > MAX_GAP_INTERVALS / rate
    if gap.any():
        i = int(np.argmax(gap)) + 1
        raise _error(file, "t", f"gap of {step[i - 1]:.6g} s between t[{i - 1}] = {t[i - 1]:.6g} s and "
                     f"t[{i}] = {t[i]:.6g} s, more than {MAX_GAP_INTERVALS} sample intervals "
                     f"(1/rate_hz = {1 / rate:.6g} s): a clock jump or lost data")

    dims: dict[str, int] = {"n": len(t)}
    fields = {}
    for field, spec in schema.items():
        if field == "t":
            continue
        a = np.asarray(arrays[field])
        _check_shape(a, spec.shape, dims, file, field)
        if spec.kind == "count":
            if a.dtype.kind not in "iu":
                raise _error(file, field, f"expected integer ADC counts, got dtype {a.dtype}")
            _check_counts(a, cmax, file, field)  # on the stored dtype: the message shows the value on disk
            a = a.astype(np.int64)
        else:
            if a.dtype.kind != "f":
                raise _error(file, field, f"expected a float dtype, got {a.dtype}")
            if a.dtype.itemsize not in _FLOAT_BYTES:  # float16: 11 significant bits, 0.25 px at 500 px
                raise _error(file, field, f"expected dtype float32 or float64, got {a.dtype}")
            a = a.astype(np.float64)
            _check_finite(a, file, field)
            _check_plausible(a, spec.unit, file, field)
        a.flags.writeable = False
        fields[field] = a
    t = t.copy()
    t.flags.writeable = False
    return Stream(t=t, fields=fields, units=dict(smeta["units"]), rate_hz=float(rate))


def _check_shape(a: np.ndarray, spec: tuple[str | int, ...], dims: dict[str, int], file: Path, field: str) -> None:
    expected = tuple(dims.get(s, "?") if isinstance(s, str) else s for s in spec)
    ok = a.ndim == len(spec) and all(e == "?" or e == g for e, g in zip(expected, a.shape))
    if not ok:
        raise _error(file, field, f"wrong shape: expected {_tuple(spec)} = {_tuple(expected)}, got {a.shape}")
    for s, size in zip(spec, a.shape):
        if isinstance(s, str):
            if size < 1:
                raise _error(file, field, f"{s} = 0: expected at least one")
            dims.setdefault(s, size)


def _tuple(items: tuple) -> str:
    """(n, 2) and (n,) as Python prints shapes, with symbols unquoted."""
    return f"({', '.join(map(str, items))}{',' if len(items) == 1 else ''})"


def _at(idx: tuple[int, ...]) -> str:
    return f"frame {idx[0]}" + (f" (index {idx})" if len(idx) > 1 else "")


def _check_finite(a: np.ndarray, file: Path, field: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = _first_index(bad)
        raise _error(file, field, f"non-finite value {a[idx]} at {_at(idx)}")


def _check_plausible(a: np.ndarray, unit: str, file: Path, field: str) -> None:
    """Every value within PLAUSIBLE[unit]: catches wrong units and scales (force in mN, pressure in
    a wrong sign or unit, pixels of a diverged tracker)."""
    if unit not in PLAUSIBLE:
        return
    lo, hi, why = PLAUSIBLE[unit]
    bad = (a < lo) | (a > hi)
    if bad.any():
        idx = _first_index(bad)
        raise _error(file, field, f"implausible value {a[idx]:.6g} {unit} at {_at(idx)}: expected {lo:g} to "
                     f"{hi:g} {unit} ({why}; datasets/README.md, plausible ranges): wrong unit or scale?")


def _check_spans(streams: Mapping[str, Stream], meta: Mapping[str, Any], root: Path) -> None:
    """Every stream's clock covers the recording, [0, duration_s], to within CLOCK_TOLERANCE_S at
    both ends (clocks are not synchronised, but each is zeroed at the recording's start)."""
    duration, tol = meta["duration_s"], CLOCK_TOLERANCE_S
    for name, s in streams.items():
        file, t, last = root / meta["streams"][name]["file"], s.t, len(s.t) - 1
        if abs(t[0]) > tol:
            raise _error(file, "t", f"starts at t[0] = {t[0]:.6g} s, more than {tol:g} s from the recording's "
                         f"start (t = 0): every stream's clock must be zeroed at the start of the recording")
        if t[last] > duration + tol:
            raise _error(file, "t", f"runs past the recording: t[{last}] = {t[last]:.6g} s > duration_s + "
                         f"{tol:g} s = {duration + tol:.6g} s")
        if t[last] < duration - tol:
            raise _error(file, "t", f"ends early: t[{last}] = {t[last]:.6g} s < duration_s - {tol:g} s = "
                         f"{duration - tol:.6g} s (a stream stopped, or duration_s is wrong)")


def _check_recording(meta: Any, arrays: Mapping[str, Mapping[str, Any]], root: Path) -> dict[str, Stream]:
    """Validate every stream of a recording whose meta passed `_check_recording_meta`; the writer
    and the loader share this, so nothing is written that would not load."""
    cmax = 2 ** meta["board"]["adc_bits"] - 1
    streams = {}
    for name, smeta in meta["streams"].items():
        file = root / smeta["file"]
        if name not in arrays:
            raise _error(file, None, f"missing file (stream '{name}')")
        streams[name] = _check_stream(name, arrays[name], smeta, file, cmax)
    _check_spans(streams, meta, root)  # after every stream's own checks: a broken clock reads as that
    return streams


# ------------------------------------------------------------------------------------------ datasets


def _check_camera(camera: Any, file: Path) -> None:
    _require_keys(camera, tuple(_CAMERA_SHAPES), file)
    for key, shape in _CAMERA_SHAPES.items():
        try:
            a = np.asarray(camera[key])
        except ValueError:  # ragged nested lists
            raise _error(file, key, f"expected a {shape} array of numbers, got a ragged list") from None
        if a.dtype.kind not in "iuf":
            raise _error(file, key, f"expected numbers, got {camera[key]!r}")
        if a.shape != shape:
            raise _error(file, key, f"wrong shape: expected {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise _error(file, key, f"non-finite value at index {_first_index(~np.isfinite(a))}")
    R = np.asarray(camera["R"], dtype=float)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise _error(file, "R", "not a rotation matrix (R Rᵀ ≠ I or det R < 0)")
    size = camera["image_size"]
    if not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size):
        raise _error(file, "image_size", f"expected [width, height] in positive integer pixels, got {size!r}")
    _check_intrinsics(np.asarray(camera["K"], dtype=float), size, file)


def _check_intrinsics(K: np.ndarray, size: list[int], file: Path) -> None:
    """A pinhole K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (OpenCV's): fx, fy > 0 (a zero focal length
    makes every marker NaN, a negative one mirrors the image) and the principal point inside the image."""
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or not math.isclose(K[2, 2], 1.0, rel_tol=1e-9):
        raise _error(file, "K", f"expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1))):
        if not K[i, j] > 0:
            raise _error(file, "K", f"focal length {name} = K[{i}][{j}] = {float(K[i, j])!r} px: expected > 0")
    for name, i, extent in (("cx", 0, size[0]), ("cy", 1, size[1])):
        if not 0 <= K[i, 2] <= extent:
            raise _error(file, "K", f"principal point {name} = K[{i}][2] = {float(K[i, 2])!r} px outside the "
                         f"image (0 to {extent} px; image_size = {list(size)})")


def _check_pixels(camera: Mapping[str, Any], recordings: Mapping[str, Recording]) -> None:
    """Marker pixels of every recording within the camera's image widened by PIXEL_MARGIN."""
    w, h = camera["image_size"]
    m = PIXEL_MARGIN
    lo, hi = np.array([-m * w, -m * h]), np.array([(1 + m) * w, (1 + m) * h])
    for rec in recordings.values():
        file = rec.path / rec.meta["streams"]["camera"]["file"]
        for field in ("markers_px", "base_px"):
            a = rec["camera"][field]
            bad = ((a < lo) | (a > hi)).any(axis=-1)
            if bad.any():
                idx = _first_index(bad)
                x, y = a[idx]
                raise _error(file, field, f"pixel ({x:g}, {y:g}) at {_at(idx)} outside the {w} x {h} image "
                             f"widened by {m:g} of its size each side (x {lo[0]:g} to {hi[0]:g}, "
                             f"y {lo[1]:g} to {hi[1]:g} px; camera.json image_size): not a tracked marker")


def _check_dataset_meta(meta: Any, file: Path) -> None:
    _require_keys(meta, _DATASET_KEYS, file)
    _check_format(meta["format"], DATASET_FORMAT, file)
    _name(meta["device"], file, "device")
    if not isinstance(meta["description"], str):
        raise _error(file, "description", f"expected a string, got {meta['description']!r}")
    recs = meta["recordings"]
    if not isinstance(recs, dict) or not recs:
        raise _error(file, "recordings", "expected a non-empty JSON object {session: relative_dir}")
    dirs = set()
    for session, rel in recs.items():
        _name(session, file, f"recordings.{session}")
        rel = _relative_path(rel, file, f"recordings.{session}")
        if rel in dirs:
            raise _error(file, f"recordings.{session}", f"directory {str(rel)!r} used twice")
        dirs.add(rel)
    cam = _name(meta["camera"], file, "camera")  # also rules out truth.json
    if not cam.endswith(".json"):
        raise _error(file, "camera", f"expected a '.json' file name, got {cam!r}")


def _check_consistency(meta: dict[str, Any], recordings: Mapping[str, Recording], file: Path) -> None:
    """Every recording belongs to the dataset's device and session, with the same sensor, markers
    and instruments (a pressure stream in all or none)."""
    first = next(iter(recordings.values()))
    for session, rec in recordings.items():
        meta_file = rec.path / "meta.json"
        if rec.device != meta["device"]:
            raise _error(meta_file, "device", f"device mismatch: {file.name} says {meta['device']!r}, "
                         f"got {rec.device!r}")
        if ("pressure" in rec.streams) != ("pressure" in first.streams):
            has, lacks = (session, first.session) if "pressure" in rec.streams else (first.session, session)
            raise _error(meta_file, "streams", f"a pressure stream in recording {has!r} but not in {lacks!r}: "
                         "one device, one set of instruments")
        if rec.session != session:
            raise _error(meta_file, "session", f"listed as {session!r} in {file.name}, got {rec.session!r}")
        for attr, stream, field in (("n_seg", "sensor", "counts"), ("n_markers", "camera", "markers_px")):
            if getattr(rec, attr) != getattr(first, attr):
                raise _error(rec.path / rec.meta["streams"][stream]["file"], field,
                             f"{attr} = {getattr(rec, attr)} differs from {getattr(first, attr)} "
                             f"in recording '{first.session}'")


# ---------------------------------------------------------------------------------------------- loader


_Truth = frozenset[tuple[int, int]]  # (st_dev, st_ino) of the truth files a loader must not open


def _truth_files(*dirs: Path) -> _Truth:
    """Identities (device, inode) of the truth files that may sit in these directories, from
    os.stat alone: a truth file is never opened, and no directory is listed."""
    ids = set()
    for d in dirs:
        try:
            st = os.stat(d / TRUTH_FILE)
        except OSError:
            continue
        if stat.S_ISREG(st.st_mode):
            ids.add((st.st_dev, st.st_ino))
    return frozenset(ids)


def _unavailable(file: Path, e: OSError) -> str:
    """What a path that cannot be stat'ed really is (a symlink loop is not a missing file)."""
    if e.errno == errno.ELOOP:
        return "symlink loop (resolving it never ends)"
    if e.errno in (errno.ENOENT, errno.ENOTDIR):
        if os.path.islink(file):
            return f"broken symlink (points to {os.readlink(file)!r}, which does not exist)"
        for p in file.parents:  # the file may be fine and a directory above it not
            if os.path.islink(p) and not os.path.exists(p):
                return f"missing file ({p} is a broken symlink to {os.readlink(p)!r})"
            if os.path.exists(p) and not os.path.isdir(p):
                return f"missing file ({p} is a file, not a directory)"
        return "missing file"
    if e.errno == errno.EACCES:
        return "cannot access the file: permission denied (on a directory above it?)"
    return f"cannot access the file: {e.strerror or e}"


def _read_bytes(file: Path, truth: _Truth) -> bytes:
    """The bytes of a regular file, after refusing anything else: a missing file, a broken symlink
    or a symlink loop, a directory, a FIFO or device, and any file that *resolves* to a truth file
    (by the resolved path's name or by inode: a symlink or a hard link to truth.json under any
    name), which is refused before it is opened."""
    try:
        st = os.stat(file)
    except OSError as e:
        raise _error(file, None, _unavailable(file, e)) from None
    if stat.S_ISDIR(st.st_mode):
        raise _error(file, None, "is a directory, expected a file")
    if not stat.S_ISREG(st.st_mode):
        raise _error(file, None, "not a regular file (a FIFO, socket or device?)")
    real = Path(os.path.realpath(file))
    if real.name == TRUTH_FILE:
        raise _error(file, None, f"resolves to {real}: the loader never reads the lab's ground truth")
    if (st.st_dev, st.st_ino) in truth:
        raise _error(file, None, f"resolves to {real}, the same file as {TRUTH_FILE} (a hard link): "
                     f"the loader never reads the lab's ground truth")
    try:
        with open(file, "rb") as f:
            return f.read()
    except PermissionError:
        raise _error(file, None, "cannot read the file: permission denied") from None
    except OSError as e:
        raise _error(file, None, f"cannot read the file: {e.strerror or e}") from None


def _read_json(file: Path, truth: _Truth = frozenset()) -> Any:
    data = _read_bytes(file, truth)
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _error(file, None, f"not valid JSON: {e}") from None


def _read_npz(file: Path, truth: _Truth = frozenset()) -> dict[str, np.ndarray]:
    data = _read_bytes(file, truth)
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)  # never unpickle: a data file must not run code
        if isinstance(npz, np.lib.npyio.NpzFile):
            with npz:  # object arrays fail here, at access
                return {key: npz[key] for key in npz.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise _error(file, None, f"unreadable .npz: {e}") from None
    raise _error(file, None, "not an .npz archive (a single .npy array?)")


def load_recording(path: str | Path) -> Recording:
    """Load and validate one recording directory (meta.json + the .npz files it names).

    Opens only the files meta.json names, and none that resolves to a truth file (its own
    directory's or its dataset's truth.json, or any file named so); raises DatasetError naming
    file, field and problem.
    """
    return _load_recording(Path(path), frozenset())


def _load_recording(path: Path, truth: _Truth) -> Recording:
    truth = truth | _truth_files(path, path.parent)
    meta = _upgraded(_read_json(path / "meta.json", truth), RECORDING_FORMAT)
    _check_recording_meta(meta, path / "meta.json")
    arrays = {name: _read_npz(path / s["file"], truth) for name, s in meta["streams"].items()}
    return Recording(path=path, meta=meta, streams=_check_recording(meta, arrays, path))


def load_dataset(path: str | Path) -> Dataset:
    """Load and validate a dataset directory: dataset.json, its camera file and every recording.

    Reads only the files dataset.json names and never lists the directory, so `truth.json` (the
    lab's ground truth) is never opened nor seen; a named file that resolves to a truth file (a
    symlink or hard link) is refused unopened. Raises DatasetError naming file, field and problem.
    """
    path = Path(path)
    file = path / "dataset.json"
    guard = _truth_files(path)
    meta = _upgraded(_read_json(file, guard), DATASET_FORMAT)
    _check_dataset_meta(meta, file)
    camera = _read_json(path / meta["camera"], guard)
    _check_camera(camera, path / meta["camera"])
    recordings = {s: _load_recording(path / rel, guard) for s, rel in meta["recordings"].items()}
    _check_consistency(meta, recordings, file)
    _check_pixels(camera, recordings)
    return Dataset(path=path, device=meta["device"], description=meta["description"], camera=camera,
                   recordings=recordings)


# ---------------------------------------------------------------------------------------------- writer


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _dumps(obj: Any, file: Path) -> str:
    try:  # allow_nan=False: NaN is not JSON, other readers would choke on it
        return json.dumps(obj, indent=2, allow_nan=False, default=_json_default) + "\n"
    except (TypeError, ValueError) as e:
        raise _error(file, None, f"cannot write as JSON: {e}") from None


def _as_json(obj: Any, file: Path) -> Any:
    """What the loader would read back: numpy scalars become numbers, tuples lists."""
    return json.loads(_dumps(obj, file))


def _fsync_write(file: Path, write: Callable[[Any], None]) -> None:
    with open(file, "xb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())  # data on disk before the rename publishes it


def _fsync_dir(d: Path) -> None:
    if hasattr(os, "O_DIRECTORY"):  # POSIX; on Windows the rename is what there is
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _refuse_existing(path: Path) -> None:
    if path.exists() or path.is_symlink():
        raise FileExistsError(f"{path}: already exists; recordings and datasets are never overwritten")


def _atomic_dir(path: Path, fill: Callable[[Path], None]) -> Path:
    """Build a directory with `fill(tmp)` in a hidden sibling and rename it to `path`: readers see
    nothing or all of it. (POSIX rename would silently replace an *empty* directory created at
    `path` in the meantime; anything non-empty makes it fail.)"""
    _refuse_existing(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.partial"
    tmp.mkdir()  # not mkdtemp: that would leave the published directory mode 0700
    try:
        fill(tmp)
        _fsync_dir(tmp)
        _refuse_existing(path)
        try:
            os.rename(tmp, path)
        except OSError as e:
            raise FileExistsError(f"{path}: already exists; recordings and datasets are never overwritten") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(path.parent)
    return path


def _prepare_recording(meta: Mapping[str, Any], streams: Mapping[str, Mapping[str, Any]], path: Path) -> Recording:
    """Validate in memory, exactly as load_recording would read it back from `path`."""
    meta = _as_json({"format": RECORDING_FORMAT, **meta}, path / "meta.json")
    _check_recording_meta(meta, path / "meta.json")
    for name in streams:
        if name not in meta["streams"]:
            raise _error(path / "meta.json", "streams", f"stream '{name}' given but not described here")
    return Recording(path=path, meta=meta, streams=_check_recording(meta, streams, path))


def _write_recording_files(root: Path, rec: Recording) -> None:
    root.mkdir(parents=True, exist_ok=True)
    # smallest unsigned dtype that holds cmax: the loader takes any integer dtype and returns int64
    count_dtype = np.uint16 if rec.board["adc_bits"] <= 16 else np.uint32
    for name, s in rec.streams.items():
        arrays = {"t": s.t, **{f: a.astype(count_dtype) if f == "counts" else a for f, a in s.fields.items()}}
        _fsync_write(root / rec.meta["streams"][name]["file"], lambda f, a=arrays: np.savez_compressed(f, **a))
    _write_json(root / "meta.json", rec.meta)
    _fsync_dir(root)


def _write_json(file: Path, obj: Any) -> None:
    text = _dumps(obj, file)
    _fsync_write(file, lambda f: f.write(text.encode("utf-8")))


def write_recording(path: str | Path, meta: Mapping[str, Any], streams: Mapping[str, Mapping[str, Any]]) -> Path:
    """Write one recording directory, atomically, after validating it exactly as the loader does.

    meta: the meta.json content ("format" may be left out; build stream entries with `stream_meta`).
    streams: stream name → field name → array, shapes and units as in datasets/README.md (floats
    are stored as float64, counts as the smallest unsigned integer type holding 2^adc_bits − 1).
    Raises FileExistsError if `path` exists (never overwrites) and DatasetError on invalid data, in
    which case nothing is left on disk. Returns `path`.
    """
    path = Path(path)
    _refuse_existing(path)
    rec = _prepare_recording(meta, streams, path)

    def fill(tmp: Path) -> None:
        _write_recording_files(tmp, rec)
        load_recording(tmp)  # read back what is about to be published

    return _atomic_dir(path, fill)


def write_dataset(path: str | Path, dataset_meta: Mapping[str, Any], camera: Mapping[str, Any],
                  recordings: Mapping[str, tuple[Mapping[str, Any], Mapping[str, Mapping[str, Any]]]],
                  truth: Mapping[str, Any] | None = None) -> Path:
    """Write a whole dataset directory, atomically and never over an existing one.

    dataset_meta: {"device", "description"} at least; "format", "camera" ("camera.json") and
    "recordings" ({session: session}) are filled in when absent. camera: the calibration dict
    (K 3×3, dist 5, R 3×3, t 3, image_size [w, h]). recordings: session → (meta, streams) as for
    `write_recording`. truth: the lab's ground truth, written to truth.json, which no loader reads.
    Raises FileExistsError or DatasetError (then nothing is left on disk). Returns `path`.
    """
    path = Path(path)
    _refuse_existing(path)
    file = path / "dataset.json"
    meta = _as_json({"format": DATASET_FORMAT, "camera": CAMERA_FILE,
                     "recordings": {s: s for s in recordings}, **dataset_meta}, file)
    _check_dataset_meta(meta, file)
    if set(meta["recordings"]) != set(recordings):
        raise _error(file, "recordings", f"lists {sorted(meta['recordings'])}, but recordings given "
                     f"for {sorted(recordings)}")
    camera = _as_json(camera, path / meta["camera"])
    _check_camera(camera, path / meta["camera"])
    prepared = {s: _prepare_recording(*recordings[s], path / rel) for s, rel in meta["recordings"].items()}
    _check_consistency(meta, prepared, file)
    _check_pixels(camera, prepared)
    if truth is not None:
        _dumps(truth, path / TRUTH_FILE)  # fail before anything is written

    def fill(tmp: Path) -> None:
        _write_json(tmp / "dataset.json", meta)
        _write_json(tmp / meta["camera"], camera)
        if truth is not None:
            _write_json(tmp / TRUTH_FILE, truth)
        for s, rec in prepared.items():
            _write_recording_files(tmp / meta["recordings"][s], rec)
        load_dataset(tmp)  # read back what is about to be published

    return _atomic_dir(path, fill)


# ------------------------------------------------------------------------------ serial line of the board

# version 1: "S,<t_us>,<c0>,...*<XX>", an XOR checksum (misses swapped characters and any even number of
# identical flips); version 2: a sentence letter, "2", a sequence number and a CRC-16 (below)
_SENSOR_LINE = re.compile(r"S((?:,[0-9]+)+)\*([0-9A-Fa-f]{2})", re.ASCII)
_LINE_V2 = re.compile(r"([SP]2(?:,-?[0-9]+)+)\*([0-9A-Fa-f]{4})", re.ASCII)
_T_US_DIGITS, _T_US_MAX = 20, 2 ** 64 - 1  # the board's 64-bit microsecond counter
_COUNT_DIGITS, _COUNT_MAX = 10, 2 ** 32 - 1  # adc_bits <= 32; also the 32-bit sequence counter
_MPA_DIGITS, _MPA_MAX = 10, 2 ** 31 - 1  # a signed 32-bit pressure in mPa (+-2.1 MPa)
LINE_KINDS = {"S": "sensor", "P": "pressure"}
"""Sentence letter -> the stream its samples belong to."""


class BoardLine(NamedTuple):
    """One parsed board line. kind: "sensor" or "pressure"; version: 1 or 2; seq: the board's
    per-sentence sample counter (version 2; None for version 1); t_s: board clock [s];
    values: sensor (n_seg,) int64 ADC counts, pressure (1,) float64 [Pa]."""

    kind: str
    version: int
    seq: int | None
    t_s: float
    values: np.ndarray


def _max_line(n_seg: int) -> int:
    """Longest line worth parsing [characters]: 8 segments make <= 75 bytes; anything over this bound
    (n_seg fields of 10 digits, with room for a wrong field count) is not a board line."""
    return max(4096, 64 + 2 * 11 * n_seg)


def _excerpt(line: str | bytes) -> str:
    """The line for a message: whole if short, else its start and its length."""
    return repr(line) if len(line) <= 80 else f"{line[:60]!r}... ({len(line)} characters)"


def _xor(payload: str) -> int:
    c = 0
    for b in payload.encode("ascii"):
        c ^= b
    return c


def crc16(payload: str) -> int:
    """CRC-16/CCITT-FALSE (polynomial 0x1021, initial 0xFFFF, no reflection, no final XOR) of the
    ASCII payload: it detects every error burst of <= 16 bits, so every swap of two adjacent
    characters and every single corrupted character."""
    return binascii.crc_hqx(payload.encode("ascii"), 0xFFFF)


def _check_time(t_s: Any) -> int:
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float, np.integer, np.floating)) \
            or not math.isfinite(t_s) or t_s < 0 or round(float(t_s) * 1e6) > _T_US_MAX:
        raise SerialFormatError(f"board line: 't_s': expected a finite time >= 0 s that fits the board's "
                                f"64-bit microsecond counter, got {t_s!r}")
    return round(float(t_s) * 1e6)


def _check_counts_out(counts: Any) -> np.ndarray:
    counts = np.asarray(counts)
    if counts.ndim != 1 or counts.size == 0 or counts.dtype.kind not in "iu" or (counts < 0).any() \
            or (counts > _COUNT_MAX).any():
        raise SerialFormatError(f"board line: 'counts': expected (n_seg,) integers in [0, 2^32 - 1], got {counts!r}")
    return counts


def format_sensor_line(t_s: float, counts: Any) -> str:
    """One sample in the board's version-1 line (legacy firmware): `S,<t_us>,<c0>,...,<c_{n-1}>*<XX>\\n`.

    t_s: board time [s] (>= 0, sent as whole microseconds); counts: (n_seg,) non-negative integers.
    XX is the XOR of the bytes strictly between 'S' and '*', two uppercase hex digits (as NMEA 0183).
    New firmware sends version 2 (`format_board_line`).
    """
    t_us, counts = _check_time(t_s), _check_counts_out(counts)
    payload = "," + ",".join(str(int(v)) for v in (t_us, *counts))
    return f"S{payload}*{_xor(payload):02X}\n"


def format_board_line(kind: str, seq: int, t_s: float, values: Any) -> str:
    """One sample in the board's version-2 line: `<L>2,<seq>,<t_us>,<v0>,...*<CCCC>\\n`.

    kind: "sensor" (L = S; values (n_seg,) ADC counts) or "pressure" (L = P; values: one pressure
    [Pa], sent as whole millipascals, signed); seq: the sentence's sample counter, 0 ... 2^32 - 1
    (a gap in it is a lost line); t_s: board time [s]. CCCC: `crc16` of every byte before '*',
    four uppercase hex digits.
    """
    letters = {v: k for k, v in LINE_KINDS.items()}
    if kind not in letters:
        raise SerialFormatError(f"board line: 'kind': expected one of {sorted(letters)}, got {kind!r}")
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or not 0 <= seq <= _COUNT_MAX:
        raise SerialFormatError(f"board line: 'seq': expected an integer in [0, 2^32 - 1], got {seq!r}")
    t_us = _check_time(t_s)
    if kind == "sensor":
        fields = [str(int(v)) for v in _check_counts_out(values)]
    else:
        p = np.asarray(values, float).reshape(-1)
        if p.size != 1 or not np.isfinite(p[0]) or abs(round(p[0] * 1e3)) > _MPA_MAX:
            raise SerialFormatError(f"board line: 'values': expected one finite pressure within +-2.1 MPa, "
                                    f"got {values!r}")
        fields = [str(int(round(p[0] * 1e3)))]
    payload = f"{letters[kind]}2,{int(seq)},{t_us}," + ",".join(fields)
    return f"{payload}*{crc16(payload):04X}\n"


def _field_int(v: str, i: int, name: str, digits: int, limit: int, kind: str, what: str, shown: str,
               signed=False) -> int:
    """A decimal field bounded before int(): no 1 MB integer, no overflow."""
    sign = signed and v.startswith("-")
    body = v[1:] if sign else v
    if not body or (v.startswith("-") and not signed):
        raise SerialFormatError(f"board line {shown}: field {i} '{name}': {v!r} is not "
                                f"{'an integer' if signed else 'an unsigned integer'}")
    if len(body) > digits:
        raise SerialFormatError(f"board line {shown}: field {i} '{name}': {len(body)} digits (at most {digits}: {kind})")
    value = int(v)
    if abs(value) > limit:
        raise SerialFormatError(f"board line {shown}: field {i} '{name}': {v} does not fit {what}")
    return value


def parse_board_line(line: str | bytes, n_seg: int = 8) -> BoardLine:
    """Parse one board line of either version (`format_board_line`, `format_sensor_line`).

    line: str, or bytes/bytearray as read from the port (decoded as ASCII). Accepts a trailing
    "\\n" or "\\r\\n" and nothing else around the line. Raises SerialFormatError (never another
    exception, whatever the input) on a line that is not str or bytes, not ASCII or too long,
    malformed, a bad checksum (checked before the field count, so a corrupted line reads as
    corrupted), a field longer than its type allows (t_us: 20 digits < 2^64, a count or seq: 10
    digits < 2^32, a pressure: 10 digits, |p| < 2^31 mPa) or a field count other than the
    sentence's (sensor 1 + n_seg, or 2 + n_seg in version 2; pressure 3).
    """
    if isinstance(line, (bytes, bytearray)):
        try:
            line = bytes(line).decode("ascii")
        except UnicodeDecodeError as e:
            raise SerialFormatError(f"board line {_excerpt(bytes(line))}: not ASCII: byte 0x{line[e.start]:02x} "
                                    f"at index {e.start}") from None
    elif not isinstance(line, str):
        raise SerialFormatError(f"board line: expected a str or bytes line, got {type(line).__name__}")
    if len(line) > _max_line(n_seg):
        raise SerialFormatError(f"board line {_excerpt(line)}: too long: {len(line)} characters "
                                f"(at most {_max_line(n_seg)} for {n_seg} segments)")
    shown = _excerpt(line)
    body = line[:-2] if line.endswith("\r\n") else line[:-1] if line.endswith("\n") else line
    m2 = _LINE_V2.fullmatch(body)
    m1 = None if m2 else _SENSOR_LINE.fullmatch(body)
    if m1 is None and m2 is None:
        raise SerialFormatError(f"board line {shown}: malformed (expected 'S2,<seq>,<t_us>,<c0>,...*<CCCC>', "
                                f"'P2,<seq>,<t_us>,<p_mPa>*<CCCC>' or version 1 'S,<t_us>,<c0>,...*<XX>')")
    payload, checksum = (m2 or m1).groups()
    expected = crc16(payload) if m2 else _xor(payload)
    if int(checksum, 16) != expected:
        raise SerialFormatError(f"board line {shown}: bad checksum: line says {checksum.upper()}, "
                                f"bytes give {expected:0{len(checksum)}X}")
    kind = LINE_KINDS[payload[0]] if m2 else "sensor"
    fields = payload[(3 if m2 else 1):].split(",")
    lead = (["seq"] if m2 else []) + ["t_us"]
    n_values = n_seg if kind == "sensor" else 1
    values = []
    for i, v in enumerate(fields):
        if i < len(lead):
            name = lead[i]
            spec = (_T_US_DIGITS, _T_US_MAX, "a 64-bit counter", "the board's 64-bit microsecond counter") \
                if name == "t_us" else (_COUNT_DIGITS, _COUNT_MAX, "a 32-bit counter", "the 32-bit sequence counter")
            values.append(_field_int(v, i, name, *spec, shown))
        elif kind == "sensor":
            values.append(_field_int(v, i, f"c{i - len(lead)}", _COUNT_DIGITS, _COUNT_MAX, "a 32-bit ADC", "a 32-bit ADC count",
                                     shown))
        else:
            values.append(_field_int(v, i, "p_mPa", _MPA_DIGITS, _MPA_MAX, "a signed 32-bit mPa", "a signed 32-bit mPa",
                                     shown, signed=True))
    if len(values) != len(lead) + n_values:
        what = f"{' + '.join(lead)} + {n_values} {'counts' if kind == 'sensor' else 'pressure'}"
        raise SerialFormatError(f"board line {shown}: expected {len(lead) + n_values} fields ({what}), "
                                f"got {len(values)}")
    head, vals = values[:len(lead)], values[len(lead):]
    out = np.array(vals, dtype=np.int64) if kind == "sensor" else np.array(vals, float) / 1e3
    return BoardLine(kind, 2 if m2 else 1, head[0] if m2 else None, head[-1] / 1e6, out)


def parse_sensor_line(line: str | bytes, n_seg: int = 8) -> tuple[float, np.ndarray]:
    """A sensor line of either version as (t_s [s], counts (n_seg,) int64); SerialFormatError as
    `parse_board_line`, and for a line of another sentence."""
    out = parse_board_line(line, n_seg)
    if out.kind != "sensor":
        raise SerialFormatError(f"board line {_excerpt(line)}: a {out.kind} sentence, not a sensor sample")
    return out.t_s, out.values
