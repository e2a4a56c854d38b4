"""The board reader over a real pseudo-terminal with real pyserial, against the firmware emulator."""
import time

import numpy as np
import pytest
import serial

from calibration import dataset as ds
from calibration.board import BoardReader
from experiments.lab.board import BoardEmulator, Fault

FINGER_TEST = "datasets/finger_realistic/test"


def _read_all(reader, emu, extra_s=0.5, limit_s=30.0):
    got, t0 = [], time.monotonic()
    while not emu.done.is_set() and time.monotonic() - t0 < limit_s:
        got += reader.poll()
    t1 = time.monotonic()
    while time.monotonic() - t1 < extra_s:
        got += reader.poll()
    return got


@pytest.fixture(scope="module")
def finger_test():
    return ds.load_recording(FINGER_TEST)


def test_a_clean_stream_at_ten_times_real_time_arrives_whole(tmp_path, finger_test):
    link = tmp_path / "board"
    with BoardEmulator(finger_test, link, speed=10) as emu:
        with BoardReader(str(link)) as r:
            got = _read_all(r, emu)
    assert emu.overflow == 0 and len(emu.log) == len(emu.rows) > 4000  # ~1,300 lines/s, sensor and pressure
    assert [(s.stream, s.seq) for s in got] == [(s, k) for s, k, _ in emu.log]
    st = r.stats
    assert (st.lines, st.malformed, st.bad_checksum, st.gaps, st.lost, st.clock_jumps, st.reconnects) == \
        (len(emu.rows), 0, 0, 0, 0, 0, 0)
    sensor = [s for s in got if s.stream == "sensor"]
    np.testing.assert_array_equal(np.array([s.values for s in sensor]), finger_test["sensor"]["counts"])
    np.testing.assert_allclose([s.t_s for s in sensor], finger_test["sensor"].t, atol=5e-7)  # whole microseconds
    pressure = np.array([s.values[0] for s in got if s.stream == "pressure"])
    np.testing.assert_allclose(pressure, finger_test["pressure"]["pressure_pa"], atol=5e-4)  # whole mPa
    assert np.all(np.diff([s.t_host_s for s in got]) >= 0)
    # the board is played 10x fast: its clock runs 10x the host's, and the fit says so
    assert st.drift_ppm == pytest.approx(-9e5, abs=2e4)


def test_every_fault_is_survived_counted_and_nothing_sent_after_a_reconnection_is_lost(tmp_path, finger_test):
    link = tmp_path / "board"
    faults = [Fault("garbage", 2.0, size=80), Fault("bad_checksum", 4.0), Fault("truncated", 6.0),
              Fault("stall", 8.0, duration_s=0.6), Fault("unplug", 17.0, duration_s=0.3),
              Fault("clock_jump", 24.0, size=4.0)]
    with BoardEmulator(finger_test, link, speed=10, faults=faults, seed=3) as emu:
        with BoardReader(str(link), stall_s=0.3, reconnect_after_s=5.0) as r:
            got = _read_all(r, emu)
    st = r.stats
    assert [e[0] for e in emu.events] == [f.kind for f in faults]
    assert st.bad_checksum == 1 and st.malformed == 0  # the digit changed under its CRC
    assert st.resyncs == 2  # the line behind the garbage, the line behind the truncated one
    assert st.skipped_bytes > 80
    assert st.stalls >= 1 and st.reconnects == 1 and st.clock_jumps == 1 and st.board_restarts == 0
    # the stall and the unplug skipped lines (never sent); every gap in the counters is one of them
    # or one of the three corrupted lines
    assert st.gaps >= 3 and st.lost > 100
    received = {(s.stream, s.seq) for s in got}
    assert received <= {(s, k) for s, k, _ in emu.log}  # nothing corrupted got through
    t_back = st.reconnect_times[0]
    after = [(s, k) for s, k, t in emu.log if t > t_back]
    assert len(after) > 1000 and not [x for x in after if x not in received]
    # the clock jump (+4 s) is taken out of t_s: it stays continuous on the board's own rate
    sensor = [s for s in got if s.stream == "sensor"]
    dt = np.diff([s.t_s for s in sensor])
    steps = np.diff([s.seq for s in sensor])
    assert np.all(dt > 0)
    np.testing.assert_allclose(dt[steps == 1], 1 / 30, atol=2e-3)
    jumped = [s for s in sensor if s.t_board_s - s.t_s > 3.9]
    assert jumped and all(abs(s.t_board_s - s.t_s - 4.0) < 0.05 for s in jumped)


def test_version_1_lines_and_junk_over_a_pyserial_loopback():
    """A legacy board's lines (no counter, XOR checksum), junk between them and a line split over reads."""
    r = BoardReader("loop://", n_seg=8, timeout=0.01)
    assert r.poll() == []  # opens the loop port
    lines = [ds.format_sensor_line(k / 30, np.arange(8) + k).encode() for k in range(6)]
    wire = lines[0] + b"\x00\xffjunk" + lines[1] + lines[2][:10]
    r._serial.write(wire)
    first = r.poll()
    r._serial.write(lines[2][10:] + lines[3].replace(b",3,", b",9,") + b"S,12\n" + lines[4] + lines[5])
    rest = [s for _ in range(3) for s in r.poll()]
    r.close()
    assert [round(s.t_board_s * 30) for s in first] == [0, 1]
    assert [round(s.t_board_s * 30) for s in rest] == [2, 4, 5] and all(s.seq is None for s in rest)
    st = r.stats
    assert (st.lines, st.resyncs, st.bad_checksum, st.malformed) == (5, 1, 1, 1)


def test_a_port_that_is_not_there_is_retried_not_raised(tmp_path, finger_test):
    link = tmp_path / "board"
    r = BoardReader(str(link), retry_s=0.01)
    assert r.poll(0.02) == [] and not r.connected
    with BoardEmulator(finger_test, link, speed=20) as emu:
        got = []
        t0 = time.monotonic()
        while len(got) < 50 and time.monotonic() - t0 < 10:
            got += r.poll()
        emu.stop()
    r.close()
    assert len(got) >= 50 and r.stats.reconnects == 0  # the first opening is not a reconnection
    with pytest.raises(serial.SerialException):
        serial.serial_for_url(str(link))  # the emulator removed its link when it stopped
