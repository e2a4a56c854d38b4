"""The live loop, recording and camera on the bench: over a real pty, against the firmware emulator."""
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from calibration import chain as ch
from calibration import dataset as ds
from calibration import identify as idf
from calibration import journal as jn
from calibration import live as lv
from calibration import regressors as rg
from calibration import tracker as tr
from calibration.board import BoardReader, Sample
from experiments.lab.board import BoardEmulator, Fault

STRIP = "datasets/strip_realistic"
CLIP = "datasets/strip_clip"


@pytest.fixture(scope="module")
def strip_live(tmp_path_factory):
    """A briefly trained strip regressor, its calibration file, and the live model (a reduced
    model trained on 16 samples: the loop's mechanics, not its accuracy, are under test here)."""
    data = idf.prepare(STRIP)
    reg, _ = idf.fit_regressor(data, jax.random.PRNGKey(0), steps=300)
    mp = ch.model_params(data.device.material.E, 1.0)
    path = idf.save_calibration(tmp_path_factory.mktemp("cal") / "calibration_strip.npz", data.device, reg, mp)
    rec = ds.load_recording(f"{STRIP}/test")
    lm = lv.live_model(data.device, *idf.load_calibration(path, data.device)[:2], rec.board,
                       training=dict(n_samples=16), progress=False)
    return data, reg, mp, path, rec, lm


def test_a_calibration_file_round_trips_and_refuses_another_device(strip_live, tmp_path):
    data, reg, mp, path, _, _ = strip_live
    reg2, mp2, meta = idf.load_calibration(path, data.device)
    for a, b in zip(jax.tree_util.tree_leaves(reg), jax.tree_util.tree_leaves(reg2)):
        np.testing.assert_array_equal(a, b)
    assert float(mp2.log_E) == float(mp.log_E) and meta["n_seg"] == 8
    assert isinstance(reg2, rg.Ensemble) and meta["members"] == reg2.size == idf.REGRESSOR_MEMBERS
    # a file of one network (as written before the ensembles: no "members" in its metadata) loads as one
    one = idf.save_calibration(tmp_path / "one.npz", data.device, reg.member(0), mp)
    meta_one, arrays = idf.read_checkpoint(one)
    del meta_one["members"]
    idf.write_checkpoint(tmp_path / "old.npz", meta_one, arrays)
    old, _, _ = idf.load_calibration(tmp_path / "old.npz", data.device)
    assert isinstance(old, rg.StripCNN)
    np.testing.assert_array_equal(rg.apply(old, data.X["test"][:5]), rg.apply(reg.member(0), data.X["test"][:5]))
    from fem_jax import devices as dv
    with pytest.raises(idf.CheckpointError, match="not of 'finger'"):
        idf.load_calibration(path, dv.load("finger"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(idf.CheckpointError, match="bad.npz"):
        idf.load_calibration(bad, data.device)


def test_the_live_loop_over_a_pty_matches_the_offline_estimate(strip_live, tmp_path):
    """The strip's test session at 5x real time, a saturated reading injected: every line is
    journalled, the first frames warm the CNN's window up, the saturated one and the four whose
    window holds it are bad input and the loop goes on; every other frame equals the same
    estimator fed the recording directly."""
    data, _, _, _, rec, lm = strip_live
    link = tmp_path / "board"
    fe = lv.FrameEstimator(lm)
    fe.warm_up()
    journal = jn.Journal(tmp_path / "raw.journal", "strip", "live", "hand", rec.board, None, {"sensor": 30.0})
    out = tmp_path / "frames.jsonl"
    at = (5.0, 10.0, 15.0)
    with BoardEmulator(rec, link, speed=5, faults=[Fault("saturated", t, size=12) for t in at]) as emu:
        with open(out, "x") as fh:
            summary = lv.run_bench(BoardReader(str(link)), fe, journal, out=fh, progress=False,
                                   duration_s=len(rec["sensor"]) / 150 + 1.5)
    journal.close()
    frames = [json.loads(line) for line in out.read_text().splitlines()]
    n = len(rec["sensor"])
    assert len(emu.log) == n and summary["board"]["lines"] == n and summary["frames"]["sensor_lines"] == n
    assert len(frames) + sum(f["skipped"] for f in frames) == n
    assert all(set(f) == set(lv.FRAME_FIELDS) for f in frames)
    by_seq = {f["seq"]: f for f in frames}
    assert all(by_seq[k]["status"] == "warming_up" for k in range(4) if k in by_seq)
    sat = np.searchsorted(rec["sensor"].t - rec["sensor"].t[0], at)  # the first line from each time on
    bad = [f["seq"] for f in frames if f["status"] == "bad_input"]
    # the CNN's window holds a bad reading for 5 frames: a frame estimated there is bad input, and only
    # those (under overload the newest line wins: some of them may be skipped, not all three times)
    assert bad == [k for j in sat for k in range(j, j + 5) if k in by_seq] and bad
    assert summary["frames"]["status"].get("ok", 0) >= 0.9 * (len(frames) - 4 - len(bad))
    lat = summary["frames"]["latency_ms"]
    assert 0 < lat["median"] <= lat["p99"] <= lat["max"] + 0.01
    # the journal holds every line, as sent
    header, streams = jn._read_journal(tmp_path / "raw.journal")
    assert len(streams["sensor"]["t"]) == n and header["device"] == "strip"
    sent = rec["sensor"]["counts"].copy()
    sent[sat, 0] = 4095
    np.testing.assert_array_equal(streams["sensor"]["counts"], sent)
    # offline: the same estimator on the same samples, estimating exactly the frames the loop did
    off = lv.FrameEstimator(lm)
    for k, (t, c) in enumerate(zip(rec["sensor"].t, sent)):
        off.push(Sample("sensor", k, t, t, 0.0, c))
        if k in by_seq:
            r = off.estimate(Sample("sensor", k, t, t, 0.0, c), None)
            assert r["status"] == by_seq[k]["status"], k
            if r["status"] == "ok":
                np.testing.assert_allclose(r["markers_xz_m"], by_seq[k]["markers_xz_m"], atol=1e-12)


def test_a_schedule_gives_the_contact_point_of_each_moment(tmp_path):
    s = lv.Schedule(contacts=[{"t_start": 1.0, "t_end": 7.0, "pad_x_m": 0.02},
                              {"t_start": 9.0, "t_end": 15.0, "pad_x_m": 0.0425}])
    assert [s(t) for t in (0.0, 3.0, 7.9, 8.1, 20.0)] == [0.02, 0.02, 0.02, 0.0425, 0.0425]
    assert s.points() == [0.02, 0.0425] and lv.Schedule(0.065)(3.0) == 0.065
    f = tmp_path / "s.json"
    f.write_text(json.dumps([{"t_start": 0, "t_end": 1}]))
    with pytest.raises(ValueError, match=r"s.json: contacts\[0\]"):
        lv.Schedule.from_file(f)


def test_the_camera_reads_a_lossless_image_sequence_and_tracks_it():
    truth = json.loads(open(f"{CLIP}/truth.json").read())
    calib = tr.CameraCalibration.from_dict(json.loads(open(f"{STRIP}/camera.json").read()))
    frames = list(tr.camera_frames(f"{CLIP}/frame_%02d.png", rate_hz=100))
    t = np.array([f.t_host_s for f in frames])
    assert [f.index for f in frames] == list(range(8)) and np.all(np.diff(t) > 0) and t[-1] - t[0] > 0.06  # paced
    px_true = np.array(truth["pixels_px"])  # base marker first
    for f, p in zip(frames, px_true):
        markers, base, xz = tr.track_frame(f.image, calib, p.shape[0] - 1)
        assert np.linalg.norm(base - p[0]) < 0.5 and np.max(np.linalg.norm(markers - p[1:], axis=-1)) < 0.5
        assert np.all(np.diff(xz[:, 0]) > 0)
    with pytest.raises(ValueError, match="no such file"):
        tr.open_camera("nowhere.avi")


def _record_cmd(link, out, duration=None):
    cmd = [sys.executable, "-m", "experiments.record", "--port", str(link), "--device", "strip", "--board",
           f"{STRIP}/test", "--camera", f"{CLIP}/frame_%02d.png", "--camera-calibration", f"{STRIP}/camera.json",
           "--out", str(out)]
    return cmd + (["--duration", str(duration)] if duration else [])


def _children(pid: int) -> list[int]:
    """The child processes of pid (Linux /proc)."""
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as fh:
            out += [int(c) for c in fh.read().split()]
    return out


def _running(pid: int) -> bool:
    """pid exists and is not a zombie (an orphan's zombie may wait for a reaper that never comes)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_recording_killed_mid_session_leaves_a_loadable_dataset(tmp_path):
    """record, killed with SIGKILL after ~4 s of a real-time stream: its journal recovers into a
    dataset holding all but (at most) the last second before the kill, and its camera process
    ends with it."""
    rec = ds.load_recording(f"{STRIP}/test")
    link, out = tmp_path / "board", tmp_path / "session"
    with BoardEmulator(rec, link, speed=1.0):
        proc = subprocess.Popen(_record_cmd(link, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=os.environ | {"PYTHONPATH": os.getcwd()})
        journal = tmp_path / "session.journal"
        t0 = time.monotonic()
        while not list(journal.glob("chunk_*.npz")) and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        time.sleep(4.0)
        children = _children(proc.pid)   # the camera's tracking process (spawned) and its helpers
        proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL and not out.exists()
    # the camera process does not track on, an orphan, once its recorder is gone
    assert children
    while [c for c in children if _running(c)] and time.monotonic() - t_kill < 30:
        time.sleep(0.1)
    assert not [c for c in children if _running(c)], "the recorder's camera process outlived it"
    paths, report = jn.recover(journal, out)
    d = ds.load_dataset(out)
    r = d["train"]
    assert paths == [out / "train"] and journal.exists()  # recover keeps the journal
    assert r.meta["duration_s"] > 3.0 and len(r["camera"]) > 60 and len(r["sensor"]) > 90
    header, streams = jn._read_journal(journal)
    # nothing journalled more than a flush interval (+ scheduling) before the kill is missing
    assert t_kill - streams["sensor"]["t_host"][-1] < 1.5
    c, full = r["sensor"]["counts"], rec["sensor"]["counts"]  # a contiguous run of the lines sent
    assert any(np.array_equal(full[k:k + len(c)], c) for k in range(len(full) - len(c) + 1))
    with pytest.raises(FileExistsError):
        jn.recover(journal, out)


def test_a_stall_splits_a_recording_instead_of_interpolating_across_it(tmp_path):
    rec = ds.load_recording(f"{STRIP}/test")
    link, out = tmp_path / "board", tmp_path / "session"
    calib = json.loads(open(f"{STRIP}/camera.json").read())
    journal = jn.Journal(tmp_path / "j", "strip", "train", "hand", rec.board, calib, {"sensor": 30.0, "camera": 30.0})
    # the stall 5 s in: the camera's process takes 1-2 s to start, and each piece must last 2 s
    with BoardEmulator(rec, link, speed=1.0, faults=[Fault("stall", 5.0, duration_s=1.0)]):
        summary = lv.run_bench(BoardReader(str(link), stall_s=0.5), journal=journal, progress=False, duration_s=9.0,
                               camera=(f"{CLIP}/frame_%02d.png", tr.CameraCalibration.from_dict(calib), 11, 30.0))
    paths, report = journal.finish(out)
    assert summary["board"]["stalls"] == 1 and summary["board"]["lost"] >= 20  # lines due up to 0.25 s before its end are sent late
    assert [p.name for p in paths] == ["train", "train.2"] and report["pieces_dropped"] == 0
    d = ds.load_dataset(out)
    assert all(d[s].meta["duration_s"] > 2.0 for s in ("train", "train.2"))
    assert not (tmp_path / "j").exists()  # finish removed the journal: everything is in the dataset


def test_a_journal_that_cannot_make_a_dataset_says_why(tmp_path):
    rec = ds.load_recording(f"{STRIP}/test")
    with pytest.raises(jn.JournalError, match="header.json: missing"):
        jn.recover(tmp_path, tmp_path / "out")
    j = jn.Journal(tmp_path / "j", "strip", "live", "hand", rec.board, None, {"sensor": 30.0})
    for t, c in zip(rec["sensor"].t[:200], rec["sensor"]["counts"]):
        j.append("sensor", t, t, c)
    j.close()
    with pytest.raises(jn.JournalError, match="a 'hand' dataset needs camera, sensor and a camera calibration"):
        jn.recover(tmp_path / "j", tmp_path / "out")
    with pytest.raises(jn.JournalError, match="'arm' session needs a force-torque stream"):
        jn.Journal(tmp_path / "k", "strip", "test", "arm", rec.board, None, {"sensor": 30.0})
    with pytest.raises(FileExistsError):
        jn.Journal(tmp_path / "j", "strip", "live", "hand", rec.board, None, {"sensor": 30.0})


def test_the_command_line_dispatches_to_each_job(capsys):
    from experiments import cli

    for command in ("live", "record", "emulate", "identify", "diagnose"):
        with pytest.raises(SystemExit) as e:
            cli.main([command, "--help"])
        assert e.value.code == 0 and f"fem-jax {command}" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["bench", "live", "--help"])
    assert cli.main(["nothing"]) == 2 and "unknown command" in capsys.readouterr().err
