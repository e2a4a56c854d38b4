"""Dataset format: write → load round trips, never-overwrite and atomic writes, every rejection names
its file and field, truth.json is never touched, the sensor board's serial line format."""
import copy
import json
import re

import numpy as np
import pytest

from calibration import dataset as ds
from calibration.dataset import DatasetError, SerialFormatError
from conftest import file_access

BOARD = {"vcc_v": 3.3, "r_ref_ohm": 10_000.0, "adc_bits": 12, "rate_hz": 30.0, "divider": "sensor_low"}
RATES = {"sensor": 30.0, "camera": 30.0, "pressure": 100.0, "force": 100.0}
SIZES = {"sensor": 20, "camera": 15, "pressure": 40, "force": 50}
CAMERA = {"K": [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]], "dist": [0.01, -0.02, 0.0, 0.0, 0.0],
          "R": [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], "t": [0.0, 0.0, 0.3], "image_size": [640, 480],
          "reprojection_px": 0.21}  # keys beyond the required ones are the lab's business


def recording(rig="strip", protocol="hand", session="train", seed=0):
    """A small valid (meta, streams) pair; every stream on its own clock, offset from the others."""
    rng = np.random.default_rng(seed)
    names = ds.expected_streams(protocol, pressure=rig == "finger")
    t = {s: 0.01 * i + np.arange(SIZES[s]) / RATES[s] for i, s in enumerate(names)}
    fields = {"sensor": {"counts": rng.integers(100, 4000, (SIZES["sensor"], 8))},
              "camera": {"markers_px": rng.uniform(0, 640, (SIZES["camera"], 11, 2)),
                         "base_px": rng.uniform(0, 640, (SIZES["camera"], 2))},
              "pressure": {"pressure_pa": rng.uniform(0, 1800, SIZES["pressure"])},
              "force": {"force_n": rng.uniform(0, 5, SIZES["force"])}}
    meta = {"format": ds.RECORDING_FORMAT, "device": rig, "session": session, "protocol": protocol,
            "duration_s": 1.0, "streams": {s: ds.stream_meta(s, RATES[s]) for s in names}, "board": dict(BOARD),
            "contacts": [{"t_start": 0.1, "t_end": 0.4, "pad_x_m": 0.0425}] if protocol == "arm" else [],
            "pressure_nominal_pa": 1500.0 if rig == "finger" else None}
    return meta, {s: {"t": t[s], **fields[s]} for s in names}


def write_raw(path, meta, streams):
    """Write files as given, bypassing validation: how a broken file reaches the loader."""
    path.mkdir(parents=True)
    (path / "meta.json").write_text(json.dumps(meta))
    for name, fields in streams.items():
        np.savez(path / meta["streams"][name]["file"], **fields)


def assert_same(rec, meta, streams):
    assert rec.meta == meta
    assert set(rec.streams) == set(streams)
    for name, fields in streams.items():
        s = rec[name]
        assert s.rate_hz == meta["streams"][name]["rate_hz"] and s.units == ds.UNITS[name]
        assert set(s.fields) | {"t"} == set(fields)
        for f, a in fields.items():
            np.testing.assert_array_equal(s[f], a)
            assert s[f].dtype == (np.int64 if f == "counts" else np.float64)
            assert not s[f].flags.writeable


@pytest.mark.parametrize("rig, protocol",
                         [("strip", "hand"), ("finger", "hand"), ("finger", "arm"), ("finger", "sweep")])
def test_recording_round_trip(tmp_path, rig, protocol):
    meta, streams = recording(rig, protocol)
    assert ds.write_recording(tmp_path / "rec", meta, streams) == tmp_path / "rec"
    rec = ds.load_recording(tmp_path / "rec")
    assert_same(rec, meta, streams)
    assert (rec.device, rec.protocol, rec.session, rec.n_seg, rec.n_markers) == (rig, protocol, "train", 8, 11)
    c = streams["sensor"]["counts"]
    np.testing.assert_allclose(rec.resistance_ohm, BOARD["r_ref_ohm"] * c / (4095 - c), rtol=1e-15)


def test_dataset_round_trip(tmp_path):
    recs = {"train": recording("finger", "hand", "train", 1), "test": recording("finger", "arm", "test", 2)}
    ds.write_dataset(tmp_path / "finger", {"device": "finger", "description": "two sessions"}, CAMERA, recs,
                     truth={"E_pa": np.float64(1.37e6), "pad_forces_n": np.arange(3.0)})
    d = ds.load_dataset(tmp_path / "finger")
    assert (d.device, d.description, d.camera) == ("finger", "two sessions", CAMERA)
    assert list(d.recordings) == ["train", "test"]
    for s, (meta, streams) in recs.items():
        assert_same(d[s], meta, streams)
    on_disk = json.loads((tmp_path / "finger" / "dataset.json").read_text())
    assert on_disk == {"format": ds.DATASET_FORMAT, "camera": "camera.json", "device": "finger",
                       "description": "two sessions", "recordings": {"train": "train", "test": "test"}}
    truth = json.loads((tmp_path / "finger" / "truth.json").read_text())
    assert truth == {"E_pa": 1.37e6, "pad_forces_n": [0.0, 1.0, 2.0]}


def test_version_1_files_are_read_with_their_rig_as_the_device(tmp_path):
    """Format 1 named the device "rig"; such datasets (the bundled ones) still load."""
    path = _dataset(tmp_path)
    for file, tag in ((path / "dataset.json", "fem_jax.dataset/1"), (path / "train" / "meta.json", "fem_jax.recording/1"),
                      (path / "val" / "meta.json", "fem_jax.recording/1")):
        doc = json.loads(file.read_text())
        doc["format"], doc["rig"] = tag, doc.pop("device")
        file.write_text(json.dumps(doc))
    d = ds.load_dataset(path)
    assert d.device == "strip" and d["train"].device == "strip"
    doc = json.loads((path / "dataset.json").read_text())
    doc["format"] = ds.DATASET_FORMAT  # version 2 with the old key: refused, named
    (path / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=r"dataset\.json: 'device': missing key"):
        ds.load_dataset(path)


def test_resistance_inverts_the_divider():
    r_true = np.array([[2_000.0, 10_000.0, 47_000.0]])
    cmax = 2 ** BOARD["adc_bits"] - 1
    counts = np.round(r_true / (r_true + BOARD["r_ref_ohm"]) * cmax).astype(np.uint16)
    r = ds.resistance_ohm(counts, BOARD)
    # half a count of quantisation: dR/dc = R_ref·cmax/(cmax − c)²
    np.testing.assert_allclose(r, r_true, atol=0.5 * (BOARD["r_ref_ohm"] * cmax / (cmax - counts) ** 2).max())
    with pytest.raises(DatasetError, match=r"saturated ADC count .* at frame 0, segment 2: got 4095"):
        ds.resistance_ohm(np.array([[5, 6, 4095]]), BOARD)
    with pytest.raises(DatasetError, match=r"out of ADC range \[0, 4095\] at frame 1, segment 0"):
        ds.resistance_ohm(np.array([[5, 6], [5000, 7]]), BOARD)
    with pytest.raises(DatasetError, match=r"'board.divider'"):
        ds.resistance_ohm(counts, {**BOARD, "divider": "sensor_high"})


def test_writer_never_overwrites(tmp_path):
    meta, streams = recording(seed=0)
    ds.write_recording(tmp_path / "rec", meta, streams)
    with pytest.raises(FileExistsError, match=re.escape(str(tmp_path / "rec"))):
        ds.write_recording(tmp_path / "rec", *recording(seed=1))
    assert_same(ds.load_recording(tmp_path / "rec"), meta, streams)

    ds.write_dataset(tmp_path / "set", {"device": "strip", "description": "first"}, CAMERA, {"train": (meta, streams)})
    with pytest.raises(FileExistsError, match=re.escape(str(tmp_path / "set"))):
        ds.write_dataset(tmp_path / "set", {"device": "strip", "description": "second"}, CAMERA,
                         {"train": recording(seed=1)})
    assert ds.load_dataset(tmp_path / "set").description == "first"


def test_failed_writes_leave_nothing(tmp_path, monkeypatch):
    meta, streams = recording()
    streams["camera"]["base_px"][3, 0] = np.nan
    with pytest.raises(DatasetError, match="base_px"):
        ds.write_recording(tmp_path / "rec", meta, streams)
    with pytest.raises(DatasetError, match="base_px"):
        ds.write_dataset(tmp_path / "set", {"device": "strip", "description": ""}, CAMERA, {"train": (meta, streams)})
    assert list(tmp_path.iterdir()) == []

    calls, savez = [], np.savez_compressed

    def savez_then_fail(*args, **kw):  # a disk error half-way through the files
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return savez(*args, **kw)

    monkeypatch.setattr(np, "savez_compressed", savez_then_fail)
    with pytest.raises(OSError, match="disk full"):
        ds.write_recording(tmp_path / "rec", *recording())
    assert list(tmp_path.iterdir()) == []


# Each case breaks a valid finger arm recording; the loader (reading it from disk) and the writer
# (refusing to write it) must both reject it with the same message naming file and field.
def _set(d, keys, value):
    for k in keys[:-1]:
        d = d[k]
    if value is _DELETE:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value


_DELETE = object()


def _t_shuffled(m, s):
    s["sensor"]["t"][7] = s["sensor"]["t"][6]


def _nan(m, s):
    s["camera"]["base_px"][4, 1] = np.nan


def _inf_force(m, s):
    s["force"]["force_n"][9] = np.inf


def _saturated(m, s):
    s["sensor"]["counts"][3, 2] = 4095


def _out_of_range(m, s):
    s["sensor"]["counts"][5, 1] = -3


def _t_in_ms(m, s):
    s["pressure"]["t"] = s["pressure"]["t"] * 1e3


BAD_RECORDINGS = {
    "missing channel": (lambda m, s: _set(s, ["sensor", "counts"], _DELETE), r"sensor\.npz: 'counts': missing field"),
    "unknown channel": (lambda m, s: _set(s, ["pressure", "temp_c"], np.zeros(40)),
                        r"pressure\.npz: 'temp_c': unexpected field"),
    "wrong shape": (lambda m, s: _set(s, ["camera", "markers_px"], np.zeros((15, 11))),
                    re.escape("camera.npz: 'markers_px': wrong shape: "
                              "expected (n, n_markers, 2) = (15, ?, 2), got (15, 11)")),
    "length mismatch": (lambda m, s: _set(s, ["force", "force_n"], np.zeros(49)),
                        re.escape("force.npz: 'force_n': wrong shape: expected (n,) = (50,), got (49,)")),
    "float counts": (lambda m, s: _set(s, ["sensor", "counts"], s["sensor"]["counts"] * 1.0),
                     r"sensor\.npz: 'counts': expected integer ADC counts, got dtype float64"),
    "float32 time": (lambda m, s: _set(s, ["camera", "t"], s["camera"]["t"].astype(np.float32)),
                     r"camera\.npz: 't': expected dtype float64, got float32"),
    "wrong unit": (lambda m, s: _set(m, ["streams", "sensor", "units", "counts"], "counts"),
                   r"meta\.json: 'streams\.sensor\.units\.counts': wrong unit: expected 'count', got 'counts'"),
    "unit in mm": (lambda m, s: _set(m, ["streams", "camera", "units", "markers_px"], "mm"),
                   r"meta\.json: 'streams\.camera\.units\.markers_px': wrong unit: expected 'px', got 'mm'"),
    "NaN": (_nan, r"camera\.npz: 'base_px': non-finite value nan at frame 4 \(index \(4, 1\)\)"),
    "inf": (_inf_force, r"force\.npz: 'force_n': non-finite value inf at frame 9"),
    "non-monotonic time": (_t_shuffled, r"sensor\.npz: 't': time not strictly increasing at index 7"),
    "time in ms": (_t_in_ms, r"pressure\.npz: 't': median sample interval .* is t in seconds"),
    "saturated counts": (_saturated, r"sensor\.npz: 'counts': saturated ADC count .* at frame 3, segment 2: got 4095"),
    "counts out of range": (_out_of_range,
                            r"sensor\.npz: 'counts': count out of ADC range \[0, 4095\] at frame 5, segment 1"),
    "wrong format tag": (lambda m, s: _set(m, ["format"], "fem_jax.recording/3"),
                         r"meta\.json: 'format': unsupported format tag 'fem_jax.recording/3'"),
    "missing required stream": (lambda m, s: (_set(m, ["streams", "force"], _DELETE), _set(s, ["force"], _DELETE)),
                                r"meta\.json: 'streams': missing required stream 'force' \(an 'arm' recording"),
    "nominal pressure, no stream": (lambda m, s: (_set(m, ["streams", "pressure"], _DELETE), _set(s, ["pressure"], _DELETE)),
                                    r"meta\.json: 'pressure_nominal_pa': device 'finger' records no pressure stream"),
    "stream not for the protocol": (lambda m, s: _set(m, ["protocol"], "hand"),
                                    r"meta\.json: 'streams': unexpected stream 'force' \(a 'hand' recording"),
    "missing stream file": (lambda m, s: _set(s, ["force"], _DELETE), r"force\.npz: missing file"),
    "missing meta key": (lambda m, s: _set(m, ["board"], _DELETE), r"meta\.json: 'board': missing key"),
    "bad board": (lambda m, s: _set(m, ["board", "adc_bits"], 12.0),
                  r"meta\.json: 'board\.adc_bits': expected an integer"),
    "board rate": (lambda m, s: _set(m, ["board", "rate_hz"], 60.0), r"meta\.json: 'board\.rate_hz': 60\.0 Hz differs"),
    "arm without contacts": (lambda m, s: _set(m, ["contacts"], []), r"meta\.json: 'contacts': an arm recording lists"),
    "contact past the end": (lambda m, s: _set(m, ["contacts", 0, "t_end"], 2.0), r"meta\.json: 'contacts\[0\]'"),
    "bad protocol": (lambda m, s: _set(m, ["protocol"], "poke"), r"meta\.json: 'protocol': expected one of"),
}


@pytest.mark.parametrize("case", list(BAD_RECORDINGS))
def test_loader_and_writer_reject(tmp_path, case):
    break_it, message = BAD_RECORDINGS[case]
    meta, streams = recording("finger", "arm")
    break_it(meta, streams)
    write_raw(tmp_path / "raw", meta, streams)
    with pytest.raises(DatasetError, match=message):
        ds.load_recording(tmp_path / "raw")
    with pytest.raises(DatasetError, match=message):
        ds.write_recording(tmp_path / "rec", meta, streams)
    assert not (tmp_path / "rec").exists()


def test_loader_rejects_unreadable_files(tmp_path):
    meta, streams = recording()
    ds.write_recording(tmp_path / "rec", meta, streams)
    with pytest.raises(DatasetError, match=r"meta\.json: missing file"):
        ds.load_recording(tmp_path)
    sensor = tmp_path / "rec" / "sensor.npz"
    sensor.chmod(0o644)
    np.savez(sensor, t=streams["sensor"]["t"], counts=np.array([object()] * 20))  # pickled: never unpickled
    with pytest.raises(DatasetError, match=r"sensor\.npz: unreadable \.npz: .*allow_pickle"):
        ds.load_recording(tmp_path / "rec")
    (tmp_path / "rec" / "meta.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"meta\.json: not valid JSON"):
        ds.load_recording(tmp_path / "rec")


def _dataset(tmp_path, **recs):
    ds.write_dataset(tmp_path / "set", {"device": "strip", "description": ""}, CAMERA,
                     recs or {"train": recording(), "val": recording(session="val", seed=3)})
    return tmp_path / "set"


def _edit_json(file, edit):
    obj = json.loads(file.read_text())
    edit(obj)
    file.write_text(json.dumps(obj))


@pytest.mark.parametrize("file, edit, message", [
    ("camera.json", lambda c: _set(c, ["K"], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
     re.escape("camera.json: 'K': wrong shape: expected (3, 3), got (2, 3)")),
    ("camera.json", lambda c: _set(c, ["dist"], [0.0] * 4),
     re.escape("camera.json: 'dist': wrong shape: expected (5,), got (4,)")),
    ("camera.json", lambda c: _set(c, ["t"], _DELETE), r"camera\.json: 't': missing key"),
    ("camera.json", lambda c: _set(c, ["R"], np.diag([1.0, 1.0, 2.0]).tolist()), r"camera\.json: 'R': not a rotation"),
    ("camera.json", lambda c: _set(c, ["image_size"], [640.5, 480]), r"camera\.json: 'image_size'"),
    ("dataset.json", lambda d: _set(d, ["format"], "fem_jax.dataset/0"),
     r"dataset\.json: 'format': unsupported format tag"),
    ("dataset.json", lambda d: _set(d, ["camera"], "truth.json"), r"dataset\.json: 'camera': expected a plain name"),
    ("dataset.json", lambda d: _set(d, ["recordings", "val"], "../val"), r"dataset\.json: 'recordings\.val'"),
    ("dataset.json", lambda d: _set(d, ["recordings", "test"], "test"), r"test/meta\.json: missing file"),
    ("dataset.json", lambda d: _set(d, ["device"], "finger"),
     r"train/meta\.json: 'device': device mismatch: dataset\.json says 'finger', got 'strip'"),
    ("dataset.json", lambda d: _set(d, ["recordings"], {"val": "train"}),
     r"train/meta\.json: 'session': listed as 'val'"),
])
def test_load_dataset_rejects(tmp_path, file, edit, message):
    path = _dataset(tmp_path)
    _edit_json(path / file, edit)
    with pytest.raises(DatasetError, match=message):
        ds.load_dataset(path)


def test_dataset_rejects_inconsistent_recordings(tmp_path):
    meta, streams = recording(session="val")
    streams["sensor"]["counts"] = streams["sensor"]["counts"][:, :7]
    with pytest.raises(DatasetError, match=r"val/sensor\.npz: 'counts': n_seg = 7 differs from 8 in recording 'train'"):
        _dataset(tmp_path, train=recording(), val=(meta, streams))
    with pytest.raises(DatasetError, match=r"train/meta\.json: 'device': device mismatch"):
        _dataset(tmp_path, train=recording("finger", "hand"))
    meta, streams = recording("strip", "hand", "val")  # no pressure stream, but of the finger
    meta["device"] = "finger"
    with pytest.raises(DatasetError, match=r"val/meta\.json: 'streams': a pressure stream in recording 'train' but not"):
        ds.write_dataset(tmp_path / "set", {"device": "finger", "description": ""}, CAMERA,
                         {"train": recording("finger", "hand"), "val": (meta, streams)})
    with pytest.raises(DatasetError, match=r"camera\.json: 'K': wrong shape"):
        ds.write_dataset(tmp_path / "set", {"device": "strip", "description": ""}, {**CAMERA, "K": [1.0]},
                         {"train": recording()})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("truth", ["garbage", "directory"])
def test_truth_json_is_never_opened(tmp_path, truth):
    path = _dataset(tmp_path)
    if truth == "garbage":
        (path / "truth.json").write_bytes(b"\x00\xff not json")
    else:
        (path / "truth.json").mkdir()
    with file_access() as events:
        d = ds.load_dataset(path)
    assert set(d.recordings) == {"train", "val"}
    assert not [e for e in events if "truth.json" in e[1]]
    assert not [e for e in events if e[0] != "open"], "the loader lists no directory"
    assert any(p.endswith("sensor.npz") for _, p in events)  # the hook did see the loader's opens


def test_serial_line_round_trip():
    counts = np.array([0, 1, 4095, 17, 250, 3000, 65535, 9])
    line = ds.format_sensor_line(1.234567, counts)
    payload = ",1234567," + ",".join(map(str, counts))
    xor = 0
    for b in payload.encode():
        xor ^= b
    assert line == f"S{payload}*{xor:02X}\n"
    for variant in (line, line.rstrip("\n") + "\r\n", line.rstrip("\n"), line.lower().replace("s,", "S,", 1)):
        t, c = ds.parse_sensor_line(variant)
        assert t == 1.234567 and c.dtype == np.int64
        np.testing.assert_array_equal(c, counts)
    rng = np.random.default_rng(0)
    for _ in range(50):
        t_us, c = int(rng.integers(0, 2**40)), rng.integers(1, 4095, 8)
        t, back = ds.parse_sensor_line(ds.format_sensor_line(t_us / 1e6, c))
        assert round(t * 1e6) == t_us
        np.testing.assert_array_equal(back, c)


def test_board_line_v2_round_trip_and_the_crc_catches_what_xor_misses():
    rng = np.random.default_rng(1)
    for _ in range(50):
        seq, t_us, c = int(rng.integers(0, 2**32)), int(rng.integers(0, 2**40)), rng.integers(1, 4095, 8)
        out = ds.parse_board_line(ds.format_board_line("sensor", seq, t_us / 1e6, c))
        assert (out.kind, out.version, out.seq) == ("sensor", 2, seq) and round(out.t_s * 1e6) == t_us
        np.testing.assert_array_equal(out.values, c)
    for p in (-10.25, 0.0, 19999.999, 2.0e6):
        out = ds.parse_board_line(ds.format_board_line("pressure", 3, 0.25, p).replace("\n", "\r\n"))
        assert (out.kind, out.seq, out.t_s) == ("pressure", 3, 0.25) and out.values.tolist() == [round(p * 1e3) / 1e3]
    # version 1 lines still parse, as sensor samples without a sequence number
    v1 = ds.parse_board_line(ds.format_sensor_line(0.5, np.arange(1, 9)))
    assert (v1.kind, v1.version, v1.seq, v1.t_s) == ("sensor", 1, None, 0.5)
    # every swap of two adjacent different characters of the payload: XOR never sees it, the CRC always does
    line1 = ds.format_sensor_line(1.234567, np.array([512, 498, 2040, 1111, 87, 3000, 4000, 9]))
    line2 = ds.format_board_line("sensor", 77, 1.234567, np.array([512, 498, 2040, 1111, 87, 3000, 4000, 9]))

    def swaps(line, start):
        body, tail = line[:line.index("*")], line[line.index("*"):]
        for i in range(start, len(body) - 1):
            if body[i] != body[i + 1]:
                yield body[:i] + body[i + 1] + body[i] + body[i + 2:] + tail

    def accepted(line):
        try:
            ds.parse_board_line(line)
            return True
        except SerialFormatError:
            return False

    v1_missed = [s for s in swaps(line1, 1) if accepted(s)]
    assert len(v1_missed) > 10  # the XOR passes every digit swap that keeps the syntax
    v2_swaps = list(swaps(line2, 0))
    assert len(v2_swaps) > 30 and not [s for s in v2_swaps if accepted(s)]


def test_board_line_v2_rejections():
    line = ds.format_board_line("sensor", 5, 0.5, np.arange(1, 9))
    with pytest.raises(SerialFormatError, match="bad checksum: line says"):
        ds.parse_board_line(line.replace(",3,", ",7,"))
    with pytest.raises(SerialFormatError, match=r"expected 6 fields \(seq \+ t_us \+ 4 counts\)"):
        ds.parse_board_line(line, n_seg=4)
    body = "S2,5,500000,1,-2,3"
    with pytest.raises(SerialFormatError, match="field 3 'c1'.*not an unsigned integer"):
        ds.parse_board_line(f"{body}*{ds.crc16(body):04X}\n", n_seg=3)
    body = "P2,1,0,5,6"
    with pytest.raises(SerialFormatError, match=r"expected 3 fields"):
        ds.parse_board_line(f"{body}*{ds.crc16(body):04X}")
    body = "S2,99999999999,0,1"
    with pytest.raises(SerialFormatError, match="'seq': 11 digits"):
        ds.parse_board_line(f"{body}*{ds.crc16(body):04X}", n_seg=1)
    with pytest.raises(SerialFormatError, match="a pressure sentence, not a sensor sample"):
        ds.parse_sensor_line(ds.format_board_line("pressure", 0, 0.0, 1.0))
    for bad in (line[:-6] + "*DB7\n", "Q2,1,2*0000", line.replace("S2", "S3"), "S2*FFFF"):
        with pytest.raises(SerialFormatError, match="malformed"):
            ds.parse_board_line(bad)
    with pytest.raises(SerialFormatError, match="'seq'"):
        ds.format_board_line("sensor", -1, 0.0, np.arange(8))
    with pytest.raises(SerialFormatError, match="'kind'"):
        ds.format_board_line("force", 0, 0.0, np.arange(8))
    with pytest.raises(SerialFormatError, match="finite pressure"):
        ds.format_board_line("pressure", 0, 0.0, float("nan"))


def test_serial_line_rejections():
    line = ds.format_sensor_line(0.5, np.arange(1, 9))
    corrupted = line.replace(",3,", ",7,")
    with pytest.raises(SerialFormatError, match="bad checksum"):
        ds.parse_sensor_line(corrupted)
    with pytest.raises(SerialFormatError, match=r"expected 5 fields \(t_us \+ 4 counts\)"):
        ds.parse_sensor_line(line, n_seg=4)
    for bad in ("", "S*00", "X,1,2*03", line.replace("*", ""), line.replace(",3,", ",-3,"), " " + line,
                line.replace(",3,", ",3.0,"), line[:-4] + "*G0\n"):
        with pytest.raises(SerialFormatError, match="malformed"):
            ds.parse_sensor_line(bad)
    assert issubclass(SerialFormatError, DatasetError) and issubclass(DatasetError, ValueError)
    with pytest.raises(SerialFormatError, match="counts"):
        ds.format_sensor_line(0.0, np.array([1.5, 2.0]))
    with pytest.raises(SerialFormatError, match="t_s"):
        ds.format_sensor_line(-1.0, np.arange(8))


def test_meta_is_not_mutated_by_the_writer(tmp_path):
    meta, streams = recording()
    meta.pop("format")  # filled in
    before = copy.deepcopy(meta)
    ds.write_recording(tmp_path / "rec", meta, streams)
    assert meta == before
    assert ds.load_recording(tmp_path / "rec").meta["format"] == ds.RECORDING_FORMAT
