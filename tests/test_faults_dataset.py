"""Faults the loader must refuse with a clear DatasetError (issue 14, "no confident wrong answers").

Each test writes a valid synthetic dataset with the package's own writer into tmp_path, breaks a copy
on disk the way a real bench or a careless script would, and checks that the loader (and, where the
fault can be written, the writer) refuses it naming the file, the field and the index. The bundled
recordings under datasets/ are never touched.
"""
import builtins
import contextlib
import errno
import io
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration import dataset as ds
from calibration.dataset import DatasetError, SerialFormatError

BOARD = {"vcc_v": 3.3, "r_ref_ohm": 10_000.0, "adc_bits": 12, "rate_hz": 30.0, "divider": "sensor_low"}
RATES = {"sensor": 30.0, "camera": 30.0, "pressure": 100.0, "force": 100.0}
OFFSETS = {"sensor": 0.016, "camera": 0.05, "pressure": 0.005, "force": 0.003}  # the lab's realistic latencies [s]
DURATION = 4.0
WIDTH, HEIGHT = 640, 480
CAMERA = {"K": [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]], "dist": [0.01, -0.02, 0.0, 0.0, 0.0],
          "R": [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], "t": [0.0, 0.0, 0.3],
          "image_size": [WIDTH, HEIGHT]}


def recording(rig="finger", protocol="arm", session="test", seed=0):
    """A valid (meta, streams) pair covering [0, DURATION] s, each stream on its own (offset) clock,
    with values a bench could produce: counts mid-range, markers inside the image, forces of a few N,
    pressures of ~15 kPa."""
    rng = np.random.default_rng(seed)
    names = ds.expected_streams(protocol, pressure=rig == "finger")
    t = {s: OFFSETS[s] + np.arange(round(DURATION * RATES[s]) + 1) / RATES[s] for s in names}
    make = {"sensor": lambda n: {"counts": rng.integers(1500, 2500, (n, 8)).astype(np.uint16)},
            "camera": lambda n: {"markers_px": rng.uniform([100.0, 100.0], [540.0, 380.0], (n, 11, 2)),
                                 "base_px": rng.uniform([100.0, 100.0], [200.0, 200.0], (n, 2))},
            "pressure": lambda n: {"pressure_pa": rng.uniform(14_000.0, 16_000.0, n)},
            "force": lambda n: {"force_n": rng.uniform(0.0, 5.0, n)}}
    fields = {s: make[s](len(t[s])) for s in names}
    meta = {"device": rig, "session": session, "protocol": protocol, "duration_s": DURATION,
            "streams": {s: ds.stream_meta(s, RATES[s]) for s in names}, "board": dict(BOARD),
            "contacts": [{"t_start": 0.5, "t_end": 3.0, "pad_x_m": 0.0425}] if protocol == "arm" else [],
            "pressure_nominal_pa": 15_000.0 if rig == "finger" else None}
    return meta, {s: {"t": t[s], **fields[s]} for s in names}


@pytest.fixture
def dataset(tmp_path):
    """A valid finger dataset written by the package's writer (test: arm; train: hand), with a
    truth.json that is itself a valid camera calibration (so reading it would go unnoticed)."""
    path = tmp_path / "finger"
    ds.write_dataset(path, {"device": "finger", "description": "faults"}, CAMERA,
                     {"test": recording(), "train": recording(protocol="hand", session="train", seed=1)},
                     truth={**CAMERA, "K": [[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]], "E_pa": 1.2e6})
    ds.load_dataset(path)  # valid as written
    return path


def rewrite_npz(file: Path, **changes):
    """Replace fields of a written .npz in place (other fields kept), bypassing the writer."""
    with np.load(file) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(changes)
    file.unlink()
    np.savez(file, **arrays)


def edit_json(file: Path, edit):
    obj = json.loads(file.read_text())
    edit(obj)
    file.unlink()
    file.write_text(json.dumps(obj))


def npz(file: Path) -> dict:
    with np.load(file) as z:
        return {k: z[k] for k in z.files}


def refused(path: Path, message: str, loader=ds.load_dataset):
    with pytest.raises(DatasetError, match=message):
        loader(path)


# ------------------------------------------------------------------------------------------- clocks


def test_a_single_clock_jump_is_refused(dataset):
    """+1 h at sample 7 of the sensor clock: the median interval is still 1/30 s. Even with
    duration_s stretched to cover it (so only the interval check can see it), it is refused."""
    sensor = dataset / "test" / "sensor.npz"
    t = npz(sensor)["t"].copy()
    t[7:] += 3600.0
    rewrite_npz(sensor, t=t)
    edit_json(dataset / "test" / "meta.json", lambda m: m.update(duration_s=float(t[-1])))
    refused(dataset, r"test/sensor\.npz: 't': gap of 3600\.03.* s between t\[6\] = .* and t\[7\] = .*"
                     r"more than 10 sample intervals")
    meta, streams = recording()
    streams["sensor"]["t"][7:] += 3600.0
    with pytest.raises(DatasetError, match=r"sensor\.npz: 't': gap of .* t\[7\]"):
        ds.write_recording(dataset.parent / "new", {**meta, "duration_s": float(streams["sensor"]["t"][-1])},
                           streams)


def test_a_stream_running_past_duration_is_refused(dataset):
    sensor = dataset / "test" / "sensor.npz"
    a = npz(sensor)
    n_more = 60  # two more seconds at 30 Hz: past duration_s by more than the 1 s tolerance
    t = np.concatenate([a["t"], a["t"][-1] + np.arange(1, n_more + 1) / 30.0])
    rewrite_npz(sensor, t=t, counts=np.concatenate([a["counts"], a["counts"][:n_more]]))
    refused(dataset, rf"test/sensor\.npz: 't': runs past the recording: t\[{len(t) - 1}\] = 6\.0.* s "
                     r"> duration_s \+ 1 s = 5 s")


def test_a_short_duration_is_refused(dataset):
    """The same fault seen from meta.json: duration_s half of what every stream recorded."""
    edit_json(dataset / "train" / "meta.json", lambda m: m.update(duration_s=2.0))
    refused(dataset, r"train/camera\.npz: 't': runs past the recording: t\[120\] = 4\.05 s > duration_s")


def test_a_stream_ending_early_is_refused(dataset):
    force = dataset / "test" / "force.npz"
    a = npz(force)
    rewrite_npz(force, t=a["t"][:150], force_n=a["force_n"][:150])  # 1.5 s of a 4 s recording
    refused(dataset, r"test/force\.npz: 't': ends early: t\[149\] = 1\.493 s < duration_s - 1 s = 3 s")


def test_camera_frames_past_the_boards_last_sample_are_left_out_and_a_broken_overlap_refused(dataset):
    """A camera that lags the board by 0.3 s (a slow USB camera: the lab's 4x latency) has frames
    after the board's last sample: those beyond EDGE_S are dropped with a warning, the others
    kept at their own instants; one 0.9 s late, a quarter of this short recording, is refused."""
    from calibration.frames import EDGE_S, aligned_frames
    from fem_jax import devices as dv

    FIT = {"rms_px": 0.3, "n_views": 12, "plane_rms_px": 0.4}   # what a camera calibration adds to CAMERA

    cam = dataset / "test" / "camera.npz"
    t_cam = npz(cam)["t"] + 0.3
    rewrite_npz(cam, t=t_cam)
    d = ds.load_dataset(dataset)
    rec = d.recordings["test"]
    ends = min(rec.streams[k]["t"][-1] for k in ("sensor", "pressure", "force"))
    with pytest.warns(UserWarning, match=r"test: (\d+) of %d camera frames lie outside" % len(t_cam)):
        f = aligned_frames(rec, {**d.camera, **FIT}, dv.load(d.device))
    np.testing.assert_array_equal(f.t, t_cam[t_cam <= ends + EDGE_S])
    assert 0 < len(t_cam) - len(f.t) < 0.1 * len(t_cam) and len(f.markers) == len(f.resistance) == len(f.t)
    rewrite_npz(cam, t=npz(cam)["t"] + 0.6)   # 0.9 s late: a quarter of this 4 s recording
    d = ds.load_dataset(dataset)
    with pytest.raises(DatasetError, match=r"test/sensor: stream covers \[0\.016, 4\.016\] s but the camera needs \[0\.950, 4\.950\] s \(less than 90% of it in common\)"):
        aligned_frames(d.recordings["test"], {**d.camera, **FIT}, dv.load(d.device))


def test_all_clocks_shifted_by_1000_s_are_refused(dataset):
    for name in ("camera", "force", "pressure", "sensor"):
        f = dataset / "test" / f"{name}.npz"
        rewrite_npz(f, t=npz(f)["t"] + 1000.0)
    refused(dataset, r"test/camera\.npz: 't': starts at t\[0\] = 1000\.05 s, more than 1 s from "
                     r"the recording's start")
    # also with duration_s moved along (the contacts then sit before every sample)
    edit_json(dataset / "test" / "meta.json", lambda m: m.update(duration_s=1004.0))
    refused(dataset, r"test/camera\.npz: 't': starts at t\[0\] = 1000\.05 s")
    meta, streams = recording()
    for s in streams.values():
        s["t"] = s["t"] + 1000.0
    with pytest.raises(DatasetError, match=r"camera\.npz: 't': starts at t\[0\] = 1000\.05"):
        ds.write_recording(dataset.parent / "new", meta, streams)


# ------------------------------------------------------------------------------------------ camera


@pytest.mark.parametrize("K, message", [
    ([[0.0, 0.0, 320.0], [0.0, 0.0, 240.0], [0.0, 0.0, 1.0]], r"'K': focal length fx = K\[0\]\[0\] = 0\.0"),
    ([[-800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]], r"'K': focal length fx = K\[0\]\[0\] = -800\.0"),
    ([[800.0, 0.0, 320.0], [0.0, -800.0, 240.0], [0.0, 0.0, 1.0]], r"'K': focal length fy = K\[1\]\[1\] = -800\.0"),
    ([[800.0, 0.0, 3200.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]],
     r"'K': principal point cx = K\[0\]\[2\] = 3200\.0 px outside the image \(0 to 640 px"),
    ([[800.0, 0.0, 320.0], [0.0, 800.0, -240.0], [0.0, 0.0, 1.0]], r"'K': principal point cy = K\[1\]\[2\] = -240"),
    ([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 0.0]], r"'K': expected \[\[fx, s, cx\], \[0, fy, cy\]"),
    ([[800.0, 0.0, 320.0], [5.0, 800.0, 240.0], [0.0, 0.0, 1.0]], r"'K': expected \[\[fx, s, cx\], \[0, fy, cy\]"),
])
def test_implausible_intrinsics_are_refused(dataset, K, message):
    edit_json(dataset / "camera.json", lambda c: c.update(K=K))
    refused(dataset, r"finger/camera\.json: " + message)
    with pytest.raises(DatasetError, match=message):
        ds.write_dataset(dataset.parent / "new", {"device": "finger", "description": ""}, {**CAMERA, "K": K},
                         {"test": recording()})


# -------------------------------------------------------------------------------- physical plausibility


def _scaled_force(s):
    s["force"]["force_n"] = s["force"]["force_n"] * 1e6


def _vacuum_beyond(s):
    s["pressure"]["pressure_pa"][17] = -5e6


def _far_marker(s):
    s["camera"]["markers_px"][4, 2, 0] = 1e12


def _float16_markers(s):
    s["camera"]["markers_px"] = s["camera"]["markers_px"].astype(np.float16)


def _float16_force(s):
    s["force"]["force_n"] = s["force"]["force_n"].astype(np.float16)


IMPLAUSIBLE = {
    "force x 1e6": (_scaled_force, "force.npz", r"'force_n': implausible value [0-9.e+]+ N at frame 0: "
                                                r"expected -1000 to 1000 N"),
    "pressure -5 MPa": (_vacuum_beyond, "pressure.npz", r"'pressure_pa': implausible value -5e\+06 Pa at frame 17: "
                                                        r"expected -110000 to 1e\+06 Pa"),
    "marker at 1e12 px": (_far_marker, "camera.npz", r"'markers_px': implausible value 1e\+12 px at frame 4 "
                                                     r"\(index \(4, 2, 0\)\): expected -100000 to 100000 px"),
    "float16 markers": (_float16_markers, "camera.npz",
                        r"'markers_px': expected dtype float32 or float64, got float16"),
    "float16 force": (_float16_force, "force.npz", r"'force_n': expected dtype float32 or float64, got float16"),
}


@pytest.mark.parametrize("case", list(IMPLAUSIBLE))
def test_implausible_values_are_refused(dataset, case):
    break_it, file, message = IMPLAUSIBLE[case]
    meta, streams = recording()
    break_it(streams)
    for name, fields in streams.items():  # the broken copy on disk, as a bad driver would leave it
        if meta["streams"][name]["file"] == file:
            (dataset / "test" / file).unlink()
            np.savez(dataset / "test" / file, **fields)
    refused(dataset, re.escape(f"test/{file}: ") + message)
    refused(dataset / "test", re.escape(f"test/{file}: ") + message, loader=ds.load_recording)
    with pytest.raises(DatasetError, match=re.escape(file) + ": " + message):
        ds.write_recording(dataset.parent / "new", meta, streams)
    assert not (dataset.parent / "new").exists()


def test_markers_outside_the_image_are_refused(dataset):
    """5,000 px is plausible for some camera, so the recording alone loads; with this dataset's
    640 x 480 camera it is not a tracked marker."""
    cam = dataset / "test" / "camera.npz"
    markers = npz(cam)["markers_px"].copy()
    markers[9, 3] = [200.0, 5000.0]
    rewrite_npz(cam, markers_px=markers)
    ds.load_recording(dataset / "test")
    refused(dataset, r"test/camera\.npz: 'markers_px': pixel \(200, 5000\) at frame 9 \(index \(9, 3\)\) "
                     r"outside the 640 x 480 image widened by 0\.5 of its size each side "
                     r"\(x -320 to 960, y -240 to 720 px")
    meta, streams = recording()
    streams["camera"]["base_px"][2] = [-1000.0, 100.0]
    with pytest.raises(DatasetError, match=r"camera\.npz: 'base_px': pixel \(-1000, 100\) at frame 2"):
        ds.write_dataset(dataset.parent / "new", {"device": "finger", "description": ""}, CAMERA,
                         {"test": (meta, streams)})
    assert not (dataset.parent / "new").exists()


def test_float32_data_still_load(dataset):
    """float32 measured values stay accepted (the documented dtypes), returned as float64."""
    cam = dataset / "test" / "camera.npz"
    rewrite_npz(cam, markers_px=npz(cam)["markers_px"].astype(np.float32))
    assert ds.load_dataset(dataset)["test"]["camera"]["markers_px"].dtype == np.float64


# ------------------------------------------------------------------------------------ clear messages


def test_wrapped_uint64_counts_show_the_stored_value(dataset):
    sensor = dataset / "test" / "sensor.npz"
    counts = npz(sensor)["counts"].astype(np.uint64)
    counts[5, 1] = np.uint64(2**64 - 3)  # -3 cast to uint64 by a driver
    rewrite_npz(sensor, counts=counts)
    refused(dataset, r"test/sensor\.npz: 'counts': count out of ADC range \[0, 4095\] at frame 5, segment 1: "
                     r"got 18446744073709551613 \(uint64; -3 wrapped to unsigned\?\)")
    with pytest.raises(DatasetError, match=r"got 18446744073709551613"):
        ds.resistance_ohm(counts, BOARD)


@pytest.mark.parametrize("target", ["meta.json", "sensor.npz"])
def test_a_directory_in_place_of_a_file(dataset, target):
    f = dataset / "test" / target
    f.unlink()
    f.mkdir()
    refused(dataset, re.escape(f"test/{target}: ") + r"is a directory, expected a file")


@pytest.mark.parametrize("target", ["camera.json", "test/meta.json", "test/camera.npz"])
def test_a_symlink_loop(dataset, target):
    f = dataset / target
    f.unlink()
    os.symlink(f.name + ".loop", f)
    os.symlink(f.name, f.parent / (f.name + ".loop"))
    refused(dataset, re.escape(f"{target}: ") + r"symlink loop")


def test_a_broken_symlink(dataset):
    f = dataset / "camera.json"
    f.unlink()
    os.symlink("calibration/camera.json", f)
    refused(dataset, r"camera\.json: broken symlink \(points to 'calibration/camera\.json', which does not exist\)")


def test_a_missing_file_still_says_missing(dataset):
    (dataset / "test" / "force.npz").unlink()
    refused(dataset, r"test/force\.npz: missing file")


_WATCH: list[list] = []


def _audit(event, args):
    if _WATCH and event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        _WATCH[-1].append(os.path.realpath(os.fsdecode(args[0])))


@contextlib.contextmanager
def opened_files():
    """Resolved paths of every file opened inside the block (PEP 578; the hook idles outside)."""
    if not getattr(opened_files, "installed", False):
        sys.addaudithook(_audit)
        opened_files.installed = True
    events: list = []
    _WATCH.append(events)
    try:
        yield events
    finally:
        _WATCH.pop()


@pytest.mark.parametrize("target, link", [
    ("camera.json", "symlink"), ("camera.json", "hardlink"), ("test/meta.json", "symlink"),
    ("test/force.npz", "symlink"), ("camera.json", "symlink to a truth.json elsewhere"),
])
def test_a_file_resolving_to_truth_is_refused_unopened(dataset, target, link):
    f = dataset / target
    truth = dataset / "truth.json"
    if link == "symlink to a truth.json elsewhere":  # not this dataset's: refused by its resolved name
        truth = dataset.parent / "lab" / "truth.json"
        truth.parent.mkdir()
        truth.write_text(json.dumps(CAMERA))
    f.unlink()
    if link == "hardlink":
        os.link(truth, f)  # same inode: a name check cannot see it
    else:
        os.symlink(os.path.relpath(truth, f.parent), f)
    with opened_files() as opened:
        refused(dataset, re.escape(f"{target}: ") + r"resolves to .*truth\.json.*: the loader never reads "
                                                    r"the lab's ground truth")
    assert os.path.realpath(truth) not in opened
    assert any(p.endswith("dataset.json") for p in opened)  # the hook did see the loader's opens


def test_truth_is_refused_through_load_recording_too(dataset):
    f = dataset / "test" / "meta.json"
    f.unlink()
    os.symlink("../truth.json", f)
    refused(dataset / "test", r"test/meta\.json: resolves to .*truth\.json", loader=ds.load_recording)


@contextlib.contextmanager
def unreadable(file: Path, monkeypatch):
    """`file` cannot be read: chmod 000 where that means something, else (as root, who reads
    anything) every open() of it raises the PermissionError the OS would."""
    if os.geteuid() != 0:
        file.chmod(0)
        try:
            yield
        finally:
            file.chmod(0o644)
        return
    target = os.path.realpath(file)
    real_open = builtins.open

    def guarded(name, *args, **kw):
        if isinstance(name, (str, bytes, os.PathLike)) and os.path.realpath(os.fsdecode(name)) == target:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fsdecode(name))
        return real_open(name, *args, **kw)

    with monkeypatch.context() as m:
        m.setattr(builtins, "open", guarded)
        m.setattr(io, "open", guarded)
        yield


@pytest.mark.parametrize("target", ["dataset.json", "camera.json", "test/meta.json", "test/sensor.npz"])
def test_unreadable_files_name_the_file(dataset, target, monkeypatch):
    with unreadable(dataset / target, monkeypatch):
        refused(dataset, re.escape(f"{target}: ") + r"cannot read the file: permission denied")


# ---------------------------------------------------------------------------------- the serial line


def _line(payload: str) -> str:
    xor = 0
    for b in payload.encode():
        xor ^= b
    return f"S{payload}*{xor:02X}\n"


def test_a_huge_digit_field_is_a_serial_format_error():
    huge = _line("," + "9" * 1_000_000 + ",1,2,3,4,5,6,7,8")
    with pytest.raises(SerialFormatError, match=rf"too long: {len(huge)} characters \(at most 4096"):
        ds.parse_sensor_line(huge)
    with pytest.raises(SerialFormatError, match=r"'t_us': 30 digits \(at most 20: a 64-bit counter\)"):
        ds.parse_sensor_line(_line("," + "1" * 30 + ",1,2,3,4,5,6,7,8"))
    with pytest.raises(SerialFormatError, match=r"'c3': 12 digits \(at most 10: a 32-bit ADC\)"):
        ds.parse_sensor_line(_line(",1000,1,2,3," + "4" * 12 + ",5,6,7,8"))
    with pytest.raises(SerialFormatError, match=r"'t_us': 99999999999999999999 does not fit the board's 64-bit"):
        ds.parse_sensor_line(_line(",99999999999999999999,1,2,3,4,5,6,7,8"))
    with pytest.raises(SerialFormatError, match=r"'c0': 9999999999 does not fit a 32-bit ADC count"):
        ds.parse_sensor_line(_line(",1000,9999999999,2,3,4,5,6,7,8"))
    # messages quote a bounded excerpt of the line, not the megabyte
    with pytest.raises(SerialFormatError) as e:
        ds.parse_sensor_line(huge)
    assert len(str(e.value)) < 300


def test_bytes_lines_are_decoded_and_other_types_refused():
    line = ds.format_sensor_line(1.5, np.arange(1, 9))
    t, c = ds.parse_sensor_line(line.encode("ascii"))
    assert t == 1.5 and c.tolist() == list(range(1, 9))
    t, c = ds.parse_sensor_line(bytearray(line.encode("ascii")))
    assert t == 1.5
    with pytest.raises(SerialFormatError, match=r"not ASCII: byte 0xff at index 3"):
        ds.parse_sensor_line(b"S,1\xff,2*00\n")
    for bad in (None, 42, ["S,1,2*03"]):
        with pytest.raises(SerialFormatError, match=rf"expected a str or bytes line, got {type(bad).__name__}"):
            ds.parse_sensor_line(bad)


def test_format_sensor_line_refuses_what_the_parser_would():
    with pytest.raises(SerialFormatError, match=r"'counts'"):
        ds.format_sensor_line(0.0, np.array([2**32, 1]))
    with pytest.raises(SerialFormatError, match=r"'t_s'"):
        ds.format_sensor_line(2.0**64 / 1e6 * 2, np.arange(8))
