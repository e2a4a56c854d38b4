"""The synthetic lab: effect signatures in the bundled recordings, the twin against the estimator,
reproducibility, configuration errors, and the tracker on the rendered clips.

Signature tests compare each single-effect recording with the no-effect one of the same rig:
both come from the same seed, so protocol, instrument noise and every other draw are the same
and the difference is the effect alone."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration import dataset as ds
from calibration import tracker as tr
from experiments.lab import config as lc
from experiments.lab import recorder
from experiments.lab import twin as tw
from fem_jax import devices as dv

DATA = Path(__file__).resolve().parent.parent / "datasets"


def _rec(name, session):
    return ds.load_recording(DATA / name / session)


def _tip(rec):
    """Tip marker pixel track (n, 2) and its times."""
    cam = rec.streams["camera"]
    return cam["t"], cam["markers_px"][:, -1]


def _same(a, b, stream):
    sa, sb = a.streams[stream], b.streams[stream]
    return all(np.array_equal(sa[f], sb[f]) for f in sa.fields) and np.array_equal(sa["t"], sb["t"])


# ------------------------------------------------------------------ instrument-only effects


@pytest.mark.parametrize("rig", ["strip", "finger"])
def test_sensor_effects_touch_only_the_sensor(rig):
    none = _rec(f"{rig}_none", "train")
    for e in ("sensor_hysteresis", "sensor_drift", "sensor_coupling"):
        r = _rec(f"{rig}_{e}", "train")
        assert _same(r, none, "camera"), e
        assert not _same(r, none, "sensor"), e
    for e in ("marker_offsets", "clamp_compliance"):
        r = _rec(f"{rig}_{e}", "train")
        assert _same(r, none, "sensor"), e  # segment bends do not see a rigid turn or a marker shift
        assert not _same(r, none, "camera"), e


def _lag(name, k):
    """mean(R - R_none | unloading) - mean(R - R_none | loading) of segment k, relative to R0."""
    R0 = _rec("strip_none", "train").resistance_ohm
    R = _rec(name, "train").resistance_ohm
    rate = np.gradient(R0[:, k])
    d = (R[:, k] - R0[:, k]) / R0[0, k]
    moving = np.abs(rate) > np.quantile(np.abs(rate), 0.5)
    return d[moving & (rate < 0)].mean() - d[moving & (rate > 0)].mean()


def test_hysteresis_signature():
    """The hysteretic reading lags the ideal one: at equal shape it reads lower while loading
    than while unloading (an effect without memory, here the coupling, shows no such lag)."""
    R0 = _rec("strip_none", "train").resistance_ohm
    k = int(np.argmax(np.ptp(R0, axis=0)))  # the most active segment
    lag = _lag("strip_sensor_hysteresis", k)
    assert lag > 1e-4 and lag > 10 * abs(_lag("strip_sensor_coupling", k))


def test_drift_grows_with_time():
    """The zero-bend resistance drifts linearly: the reading's change against the no-effect one
    has a slope of the configured rate (sign random per session), over the relaxation's wiggles."""
    rate = lc.REALISTIC["sensor_drift"]["drift_per_min"]
    for session in ("train", "val", "test"):
        a = _rec("finger_none", session).resistance_ohm
        b = _rec("finger_sensor_drift", session).resistance_ohm
        rel = (b / a - 1).mean(axis=1)
        slope = np.polyfit(np.arange(len(rel)) / 30.0, rel, 1)[0] * 60  # [1/min]
        assert 0.5 * rate < abs(slope) < 2 * rate, (session, slope)


def test_coupling_follows_the_neighbours():
    """R_meas = M R: a segment's change follows its neighbours' resistances with the gain of M
    (small against the ADC's quantisation at these bends, so fitted by least squares)."""
    a = _rec("strip_none", "train").resistance_ohm
    b = _rec("strip_sensor_coupling", "train").resistance_ohm
    d = (b - a)[:, 1:-1].ravel()
    neighbours = (a[:, :-2] + a[:, 2:] - 2 * a[:, 1:-1]).ravel()
    gain = np.polyfit(neighbours, d, 1)[0]
    c = lc.REALISTIC["sensor_coupling"]["c"]
    assert abs(gain - c / (1 + 2 * c)) < 0.2 * c


def test_ft_bias_at_zero_load():
    for name, expect in (("finger_none", 0.0), ("finger_ft_bias_drift", lc.REALISTIC["ft_bias_drift"]["bias_n"])):
        rec = _rec(name, "val")
        f = rec.streams["force"]
        free = np.ones(len(f["t"]), bool)
        for c in rec.meta["contacts"]:
            free &= (f["t"] < c["t_start"] - 0.2) | (f["t"] > c["t_end"] + 0.2)
        assert abs(f["force_n"][free].mean() - expect) < 0.02, name


def test_time_offset_delays_the_camera():
    """A latency: the camera's sample stamped t shows the body at t - offset."""
    t, a = _tip(_rec("strip_none", "train"))
    tb, b = _tip(_rec("strip_time_offset", "train"))
    lags = np.arange(0.0, 0.12, 0.002)
    err = [np.mean((b[10:-10, 1] - np.interp(tb[10:-10] - lag, t, a[:, 1])) ** 2) for lag in lags]
    assert abs(lags[int(np.argmin(err))] - lc.REALISTIC["time_offset"]["camera_s"]) < 0.006


def test_marker_offsets_are_constant_offsets():
    a = _rec("finger_none", "sweep").streams["camera"]["markers_px"]
    b = _rec("finger_marker_offsets", "sweep").streams["camera"]["markers_px"]
    d0 = (b[0] - a[0]).ravel()
    d_end = (b[-1] - a[-1]).ravel()
    assert np.sqrt(np.mean(d0 ** 2)) > 0.5  # 0.3 mm rms at 4 px/mm, well above the 0.15 px noise
    assert np.max(np.abs(d_end - d0)) < 0.8


# ------------------------------------------------------------------ mechanical effects


def test_clamp_compliance_is_a_rigid_turn():
    """Residual grows with the distance from the base (arc length x base moment)."""
    a = _rec("strip_none", "train").streams["camera"]["markers_px"]
    b = _rec("strip_clamp_compliance", "train").streams["camera"]["markers_px"]
    d = np.linalg.norm(b - a, axis=-1)  # (n, markers)
    k = np.argmax(d[:, -1])
    x = dv.load("strip").point_sets["markers"][:, 0]
    slope = np.polyfit(x, d[k], 1)
    fit = np.polyval(slope, x)
    assert d[k, -1] > 2.0 and np.max(np.abs(fit - d[k])) < 0.15 * d[k, -1]


def test_gravity_offset_at_zero_load():
    a = _rec("strip_none", "train").streams["camera"]["markers_px"][0]
    b = _rec("strip_gravity", "train").streams["camera"]["markers_px"][0]
    assert np.linalg.norm(b[-1] - a[-1]) > 3.0  # px at the tip, before any push (t = 0)
    assert np.linalg.norm(b[0] - a[0]) < np.linalg.norm(b[-1] - a[-1])


def _contact_loops(rec):
    """Per contact: (force, tip displacement along the bending direction [px]) during the push."""
    cam, f = rec.streams["camera"], rec.streams["force"]
    tip = cam["markers_px"][:, -1, 1]
    out = []
    for c in rec.meta["contacts"]:
        sel = (cam["t"] >= c["t_start"]) & (cam["t"] <= c["t_end"])
        force = np.interp(cam["t"][sel], f["t"], f["force_n"])
        out.append((force, tip[sel] - tip[sel][0]))
    return out


def _loop_area(force, disp):
    return abs(np.trapezoid(disp, force)) if hasattr(np, "trapezoid") else abs(np.trapz(disp, force))


def test_viscoelastic_creep_loop():
    """Rate-dependent body: a loop between loading and unloading of the force-tip relation."""
    areas = {}
    for name in ("finger_none", "finger_viscoelastic"):
        loops = _contact_loops(_rec(name, "val"))
        areas[name] = np.mean([_loop_area(f, d) / (np.ptp(f) * np.ptp(d)) for f, d in loops])
    assert areas["finger_viscoelastic"] > 0.02 and areas["finger_viscoelastic"] > 4 * areas["finger_none"]


def test_stiffening_reduces_the_peak_deflection():
    peaks = {}
    for name in ("finger_none", "finger_material_stiffening"):
        peaks[name] = [np.max(np.abs(d)) for _, d in _contact_loops(_rec(name, "val"))]
    # stiffening grows with strain: every push peaks lower (same seed, so the same noise), and the
    # largest pushes by well over the 0.15 px marker noise (a push near the base strains little)
    gain = np.array(peaks["finger_none"]) - np.array(peaks["finger_material_stiffening"])
    assert np.all(gain > 0) and gain.max() > 0.5, gain


def test_wall_thickness_stiffens_the_pressure_response():
    ex = {}
    for name in ("finger_none", "finger_wall_thickness"):
        _, tip = _tip(_rec(name, "sweep"))
        ex[name] = np.max(np.linalg.norm(tip - tip[0], axis=1))
    assert ex["finger_wall_thickness"] < 0.97 * ex["finger_none"]


def test_contact_location_moves_only_the_arm():
    for session in ("sweep", "train"):
        assert _same(_rec("finger_contact_location", session), _rec("finger_none", session), "camera")
    a, b = _rec("finger_none", "val"), _rec("finger_contact_location", "val")
    assert _same(a, b, "force") and not _same(a, b, "camera")


def test_realistic_differs_everywhere():
    a, b = _rec("finger_none", "val"), _rec("finger_realistic", "val")
    for s in ("sensor", "camera", "force"):
        assert not _same(a, b, s), s


def test_truth_is_separate_and_complete():
    for rig in ("strip", "finger"):
        d = ds.load_dataset(DATA / f"{rig}_realistic")
        truth = json.loads((DATA / f"{rig}_realistic" / "truth.json").read_text())
        assert truth["small_strain_modulus_pa"] == tw.TRUTH_DEFAULTS[rig]["E"]
        assert set(truth["config"]["effects"]) == set(lc.APPLIES[rig])
        assert "truth" not in json.dumps(d.recordings[next(iter(d.recordings))].meta)


# ------------------------------------------------------------------ recorder, config, tracker


def test_reproducible_by_seed(tmp_path):
    cfg = lc.make_config("strip", ("sensor_hysteresis", "marker_offsets"), seed=3, sessions={"val": 2.0})
    a = ds.load_recording(recorder.record(cfg, tmp_path / "a", progress=False) / "val")
    b = ds.load_recording(recorder.record(cfg, tmp_path / "b", progress=False) / "val")
    c = ds.load_recording(recorder.record(lc.make_config("strip", ("sensor_hysteresis", "marker_offsets"), seed=4,
                                                         sessions={"val": 2.0}), tmp_path / "c", progress=False) / "val")
    assert _same(a, b, "sensor") and _same(a, b, "camera")
    assert not _same(a, c, "camera")
    with pytest.raises(FileExistsError, match="never overwritten"):
        recorder.record(cfg, tmp_path / "a", progress=False)


def test_config_errors(tmp_path):
    with pytest.raises(lc.ConfigError, match="unknown effect 'wobble'"):
        lc.make_config("strip", ("wobble",))
    with pytest.raises(lc.ConfigError, match="does not apply to the strip"):
        lc.make_config("strip", ("wall_thickness",))
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"rig": "finger", "effects": {"gravity": {"tilt": 3}}}))
    with pytest.raises(lc.ConfigError, match=r"c.json: effect 'gravity' has unknown parameters \['tilt'\]"):
        lc.load_config(p)
    p.write_text(json.dumps({"rig": "finger", "sessions": {"val": -1}}))
    with pytest.raises(lc.ConfigError, match="duration must be > 0"):
        lc.load_config(p)
    p.write_text(json.dumps({"rig": "finger", "seed": 5, "effects": {"gravity": {}}}))
    cfg = lc.load_config(p)
    assert cfg.param("gravity", "tilt_deg") == lc.REALISTIC["gravity"]["tilt_deg"] and cfg.seed == 5


@pytest.mark.parametrize("rig", ["strip", "finger"])
def test_tracker_on_the_rendered_clip(rig):
    d = DATA / f"{rig}_clip"
    truth = json.loads((d / "truth.json").read_text())
    read = lambda f: cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
    calib = tr.calibrate_camera([read(f) for f in sorted(d.glob("target_*.png"))], square_m=truth["square_m"])
    calib = tr.plane_pose(calib, read(d / "plane.png"), square_m=truth["square_m"],
                          origin_m=truth["plane_origin_m"], axes=truth["plane_axes"])
    frames = [read(f) for f in sorted(d.glob("frame_*.png"))]
    px_true = np.array(truth["pixels_px"])
    n = px_true.shape[1]
    px = np.array([tr.detect_markers(f, n) for f in frames])
    assert np.max(np.linalg.norm(px - px_true, axis=-1)) < 0.5
    xz = tr.track_frames(frames, calib, n)
    assert np.max(np.linalg.norm(xz - np.array(truth["in_plane_xz_m"]), axis=-1)) < 0.2e-3


@pytest.mark.parametrize("body", ["strip", "finger_bellows"])
def test_the_twin_is_not_the_estimator(body):
    """With every effect off, the estimator's own model given the twin's true loads (and its true
    modulus) misses the twin's tip at the protocols' largest load by more than the signal the
    lab asks of a pressure sweep (20x the tracker's noise): a model-form gap the diagnosis can see,
    and no inverse crime."""
    from experiments.finger_design import USABLE_SWEEP
    from experiments.lab import fidelity

    out = fidelity.twin_vs_estimator(body, moduli=("truth_E",))
    assert out["tip_gap_m_truth_E"] > USABLE_SWEEP, out


# ------------------------------------------------------------------ the bellows finger on the finger rig


def test_bellows_protocols_push_the_papers_range():
    """On the bellows body the arm pushes 2.5-5 N at all four points (no base-moment cap: the box
    finger's would allow 1.5 N at 80 mm), hand pushes reach the same range, and the pressures
    are the paper's times the bellows' own scale."""
    from experiments.lab import protocols as pr

    cfg = lc.make_config("finger", (), seed=0, body="finger_bellows")
    scale = pr.FINGER_BODIES["finger_bellows"][0].pressure_scale
    loads = {s: recorder.session_loads(cfg, s, i) for i, s in enumerate(cfg.sessions)}
    assert np.isclose(loads["sweep"].pressure.max(), 2.0e3 * scale, rtol=1e-3)
    for s in ("val", "test"):
        h = loads[s]
        assert sorted(h.x) == sorted(pr.finger_arm_points("finger_bellows"))
        assert np.all(h.force.max(0) >= 2.5) and np.all(h.force.max(0) <= 5.0)
        assert np.allclose(h.pressure, (1.5e3 if s == "val" else 1.2e3) * scale)
    far = loads["val"].force.max(0)[np.argmax(loads["val"].x)]
    assert far > 0.12 / 0.080  # beyond the box finger's cap at 80 mm
    assert loads["train"].force.max() > 4.0
    assert lc.make_config("finger", (), seed=0).body == "finger_bellows"  # the rig's default body
    box = lc.make_config("finger", (), seed=0, body="finger")
    h = recorder.session_loads(box, "val", 2)
    assert np.all(h.force.max(0) <= np.minimum(5.0, 0.12 / h.x) + 1e-12)


def test_model_form_differences_name_what_the_twin_does_differently():
    twin = recorder.get_twin(recorder.twin_truth(lc.make_config("strip", ())))
    diffs = {d["what"]: d for d in tw.model_form_differences(twin)}
    assert {"mesh", "material law", "contact", "sensor", "gravity"} <= set(diffs)
    assert "constraint layer" not in diffs  # the strip has none
    assert str(twin.model.static.n_free) in diffs["mesh"]["twin"]
    assert all(d["estimator"] != d["twin"] and d["why"] for d in diffs.values())
