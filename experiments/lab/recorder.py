"""Record a dataset of one rig under one effect configuration (the lab's only output).

Pipeline per session:
1. protocol load history on a 200 Hz grid (protocols.py); the viscoelastic effect turns it into
   the effective elastic loads (twin.viscoelastic_loads);
2. quasi-static twin solves at keyframes (config.keyframe_hz; each warm-started from the last);
3. sensor-tap angles, marker and base positions at the keyframes, interpolated to the 200 Hz
   grid by cubic splines in time (the loads are smooth, see protocols.py; the interpolation
   error is measured by `interpolation_error` and reported in datasets/README.md);
4. instruments on their own clocks and rates (instruments.py, camera.py): sensor board counts,
   camera marker pixels, force-torque normal force (arm sessions), chamber pressure;
5. one atomic write of the dataset (calibration.dataset.write_dataset, which refuses to
   overwrite) with camera.json from the tracker's own calibration on rendered target views,
   and the ground truth in truth.json (which nothing in calibration/ reads).

Mechanical solves are cached per (rig, body, load history) within a process, so recording the
instrument-only effects of a rig after its no-effect condition costs no FEM solves.
"""
from __future__ import annotations

import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from calibration import dataset as ds
from calibration import tracker
from fem_jax import devices as dv

from . import camera as cam_mod
from . import instruments as ins
from . import protocols as pr
from . import twin as tw
from .config import LabConfig

SEG_LEN = np.diff(tw.SENSOR_TAPS)  # (8,) [m]
INK_SIDE = {"strip": 1.0, "finger": -1.0}  # finger: ink in tension when pressure curls it (-z)
CAMERA_HZ = 30.0
_TWINS: dict = {}
_SOLVES: dict = {}


def twin_truth(cfg: LabConfig) -> tw.TwinTruth:
    base = tw.TwinTruth(cfg.rig, **tw.TRUTH_DEFAULTS[cfg.rig], body=cfg.body)
    kw = {}
    if cfg.on("material_stiffening"):
        kw.update(c2=cfg.param("material_stiffening", "c2"), c3=cfg.param("material_stiffening", "c3"))
    if cfg.on("gravity"):
        kw["gravity_tilt_deg"] = cfg.param("gravity", "tilt_deg")
    if cfg.on("clamp_compliance"):
        kw["clamp_k"] = cfg.param("clamp_compliance", "k_" + cfg.rig)
    if cfg.on("wall_thickness"):
        kw["wall_scale"] = cfg.param("wall_thickness", "scale")
    if cfg.on("viscoelastic"):
        kw["prony"] = tuple(tuple(map(float, p)) for p in cfg.param("viscoelastic", "prony"))
    return replace(base, **kw)


def get_twin(truth: tw.TwinTruth) -> tw.Twin:
    """Twins that share a body (mesh, law) share one build (clamp, gravity and Prony terms do
    not change the model arrays)."""
    key = (truth.body, truth.c2, truth.c3, truth.wall_scale)
    if key not in _TWINS:
        _TWINS[key] = tw.build_twin(replace(truth, gravity_tilt_deg=0.0, clamp_k=float("inf"), prony=()))
    return replace(_TWINS[key], truth=truth)


def _rng(cfg: LabConfig, *stream):
    """Independent generators per purpose, so switching an effect on leaves the protocol and
    the other effects' draws unchanged."""
    names = ("protocol", "contact", "markers", "sensor", "camera", "force", "pressure", "calib")
    return np.random.default_rng([cfg.seed] + [names.index(stream[0])] + list(stream[1:]))


# each rig's protocol: (session, duration [s], rng) -> LoadHistory (protocols.py)
SESSION_PROTOCOLS = {
    "strip": lambda session, duration, rng, body: pr.strip_session(duration, rng, tw.TRUTH_DEFAULTS["strip"]["E"]),
    "finger": pr.finger_session,
}


def session_loads(cfg: LabConfig, session: str, index: int) -> pr.LoadHistory:
    rng = _rng(cfg, "protocol", index)
    h = SESSION_PROTOCOLS[cfg.rig](session, cfg.sessions[session], rng, cfg.body)
    if cfg.on("contact_location") and h.arm_force is not None:  # only the arm has a nominal point
        h.x = h.x + _rng(cfg, "contact", index).normal(0.0, cfg.param("contact_location", "sigma_m"), len(h.x))
        # the arm cannot push beyond the body: at most to the twin's last contact point
        tip = float(dv.load(cfg.body).point_sets["tip"][0, 0])  # [m] the body's length
        h.x = np.clip(h.x, tw.PAD_X0, tip - tw.PAD_END[cfg.rig](twin_truth(cfg)))
    return h


def keyframe_times(duration: float, hz: float) -> np.ndarray:
    n = max(int(np.ceil(duration * hz)), 3)
    return np.linspace(0.0, duration, n + 1)


def _twin_loads(twin: tw.Twin, loads: pr.LoadHistory, times: np.ndarray):
    """(pressure (n,) [Pa], grid pad forces (n, n_pads) [N]) at `times` [s]: the effective
    (viscoelastic) loads of the history, its point loads spread over the twin's pads."""
    channels = np.concatenate([loads.pressure[:, None], loads.force], 1)
    eff = tw.viscoelastic_loads(loads.t, channels, twin.truth.prony)
    eff = np.stack([np.interp(times, loads.t, eff[:, j]) for j in range(eff.shape[1])], 1)
    shares = tw.pad_shares(twin, loads.x) if len(loads.x) else np.zeros((0, len(twin.pad_x)))
    return eff[:, 0], eff[:, 1:] @ shares


def solve_session(twin: tw.Twin, loads: pr.LoadHistory, hz: float, progress=None) -> dict:
    """Keyframe solves of one session (cached): t_k (n_k,), U, base_moment, iterations."""
    truth = twin.truth
    key = (truth.body, truth.c2, truth.c3, truth.wall_scale, truth.gravity_tilt_deg, truth.prony, hz,
           loads.t[-1], loads.x.tobytes(), loads.force.tobytes(), loads.pressure.tobytes())
    if key in _SOLVES:
        if progress is not None:
            progress.update(len(_SOLVES[key]["t"]))
        return _SOLVES[key]
    t_k = keyframe_times(loads.t[-1], hz)
    sol = tw.solve_history(twin, *_twin_loads(twin, loads, t_k), progress)
    sol["t"] = t_k
    _SOLVES[key] = sol
    return sol


def _spline(t_k, values, t):
    return CubicSpline(t_k, values, axis=0)(t)


def marker_reference(cfg: LabConfig, twin: tw.Twin) -> np.ndarray:
    """The markers' true material points (n_m, 3) [m]: nominal, plus placement offsets in the
    x-z plane with that effect (kept inside the body)."""
    m = twin.markers.copy()
    if cfg.on("marker_offsets"):
        off = _rng(cfg, "markers").normal(0.0, cfg.param("marker_offsets", "sigma_m"), (len(m), 2))
        m[:, 0] += off[:, 0]
        m[:, 2] += off[:, 1]
        hi = np.asarray(twin.model.nodes).max(0)
        lo = np.asarray(twin.model.nodes).min(0)
        m[:, 0] = np.clip(m[:, 0], lo[0] + 1e-4, hi[0] - 1e-9)
        # the markers sit at mid-height of the face they are painted on (the finger's 3 mm
        # base, the strip's 2 mm edge): they stay on it
        top = 2 * float(np.max(twin.markers[:, 2]))
        m[:, 2] = np.clip(m[:, 2], lo[2] + 1e-4, top - 1e-4)
    return m


def instruments_for(cfg: LabConfig) -> dict:
    on = cfg.on
    hyst = ins.Hysteresis(width=cfg.param("sensor_hysteresis", "width")) if on("sensor_hysteresis") else ins.Hysteresis()
    if on("sensor_drift"):
        relax = ins.Relaxation(cfg.param("sensor_drift", "relax_amplitude"), cfg.param("sensor_drift", "relax_tau_s"))
        drift = ins.Drift(cfg.param("sensor_drift", "drift_per_min"))
    else:
        relax, drift = ins.Relaxation(), ins.Drift()
    coupling = ins.Coupling(cfg.param("sensor_coupling", "c")) if on("sensor_coupling") else ins.Coupling()
    offsets = {k: (cfg.param("time_offset", k + "_s") if on("time_offset") else 0.0) for k in ins.REALISTIC_OFFSETS}
    ft = ins.ForceSensor.realistic()
    if on("ft_bias_drift"):
        ft = replace(ft, bias=cfg.param("ft_bias_drift", "bias_n"), drift_per_min=cfg.param("ft_bias_drift", "drift_n_per_min"))
    else:
        ft = replace(ft, bias=0.0, drift_per_min=0.0)
    return dict(law=ins.SensorLaw(), hysteresis=hyst, relaxation=relax, drift=drift, coupling=coupling,
                adc=ins.ADC.realistic(), clocks={k: ins.Clock(v) for k, v in offsets.items()}, force=ft,
                pressure=ins.PressureSensor.realistic())


def record_session(cfg: LabConfig, twin: tw.Twin, session: str, index: int, cam, r0, markers_ref, progress=None):
    """(meta, streams, truth) of one session."""
    loads = session_loads(cfg, session, index)
    sol = solve_session(twin, loads, cfg.keyframe_hz, progress)
    t = loads.t
    angles = _spline(sol["t"], tw.tap_angles(twin, sol["U"]), t)
    ref = np.concatenate([markers_ref, twin.base[None]], 0)
    pos = _spline(sol["t"], tw.point_positions(twin, sol["U"], ref, sol["base_moment"]), t)  # (n, m+1, 3)
    I = instruments_for(cfg)
    clocks = I["clocks"]
    t_s, counts = ins.sensor_counts(t, np.diff(angles, axis=1), SEG_LEN, r0, I["law"], I["hysteresis"],
                                    I["relaxation"], I["drift"], I["coupling"], I["adc"], clocks["board"],
                                    _rng(cfg, "sensor", index), INK_SIDE[cfg.rig])
    if counts.min() <= 0 or counts.max() >= I["adc"].full:
        raise RuntimeError(f"{cfg.rig} {session}: sensor ADC saturated; the protocol bends beyond the divider's range")
    t_c, pos_c = ins.sample(t, pos.reshape(len(t), -1), CAMERA_HZ, clocks["camera"])
    px = cam_mod.observe(cam, pos_c.reshape(len(t_c), -1, 3), _rng(cfg, "camera", index))
    streams = {"sensor": {"t": t_s, "counts": counts},
               "camera": {"t": t_c, "markers_px": px[:, :-1], "base_px": px[:, -1]}}
    board = {"vcc_v": I["adc"].vcc, "r_ref_ohm": I["adc"].r_ref, "adc_bits": I["adc"].bits,
             "rate_hz": I["adc"].rate_hz, "divider": "sensor_low"}
    meta_streams = {"sensor": ds.stream_meta("sensor", I["adc"].rate_hz), "camera": ds.stream_meta("camera", CAMERA_HZ)}
    chamber = dv.load(cfg.body).has_pressure  # a pressure sensor on a device with a chamber
    if chamber:
        ps = I["pressure"]
        t_p, p = ps.record(t, loads.pressure, _rng(cfg, "pressure", index), clocks["pressure"])
        streams["pressure"] = {"t": t_p, "pressure_pa": p}
        meta_streams["pressure"] = ds.stream_meta("pressure", ps.rate_hz)
        if loads.arm_force is not None:
            t_f, f = I["force"].record(t, loads.arm_force, _rng(cfg, "force", index), clocks["force"])
            streams["force"] = {"t": t_f, "force_n": f}
            meta_streams["force"] = ds.stream_meta("force", I["force"].rate_hz)
    protocol = "sweep" if session == "sweep" else ("arm" if loads.arm_force is not None else "hand")
    meta = {"device": cfg.body, "session": session, "protocol": protocol, "duration_s": float(t[-1]),
            "streams": meta_streams, "board": board, "contacts": loads.contacts,
            "pressure_nominal_pa": float(loads.pressure[0]) if chamber and protocol == "arm" else None}
    truth = {"keyframes": int(len(sol["t"])), "newton_iterations_median": float(np.median(sol["iterations"])),
             "contact_x_true_m": loads.x.tolist() if protocol == "arm" else None,
             "max_tip_displacement_m": float(np.max(np.linalg.norm(pos[:, len(markers_ref) - 1] - pos[0, len(markers_ref) - 1], axis=1)))}
    return meta, streams, truth


def camera_calibration(cam, cfg: LabConfig) -> dict:
    """The rig's camera calibration as the tracker finds it from rendered target views (not the
    truth): intrinsics from tilted chessboard views, the plane pose from a board in the plane."""
    rng = _rng(cfg, "calib")
    calib = tracker.calibrate_camera(cam_mod.calibration_views(cam, rng), square_m=cam_mod.BOARD_SQUARE_M)
    image, origin, axes = cam_mod.plane_view(cam, rng)  # the lab measures where it laid the board
    calib = tracker.plane_pose(calib, image, square_m=cam_mod.BOARD_SQUARE_M, origin_m=origin, axes=axes)
    return calib.to_dict()


def record(cfg: LabConfig, out: Path, name: str = "", progress: bool = True) -> Path:
    """Record every session of the configuration into the new dataset directory `out`."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: a dataset is never overwritten; choose a new --out")
    from tqdm import tqdm

    t0 = time.time()
    truth_mech = twin_truth(cfg)
    twin = get_twin(truth_mech)
    cam = cam_mod.default_camera(cfg.rig)
    r0 = ins.SensorLaw().draw_r0(len(SEG_LEN), _rng(cfg, "sensor", 99))
    markers_ref = marker_reference(cfg, twin)
    n_kf = sum(len(keyframe_times(d, cfg.keyframe_hz)) for d in cfg.sessions.values())
    bar = tqdm(total=n_kf, desc=f"{cfg.rig} {name or out.name}", unit="solve", disable=not progress)
    recordings, session_truth = {}, {}
    for i, session in enumerate(cfg.sessions):
        meta, streams, truth = record_session(cfg, twin, session, i, cam, r0, markers_ref, bar)
        recordings[session] = (meta, streams)
        session_truth[session] = truth
    bar.close()
    # JSON has no inf: a rigid clamp is written as null
    twin_dict = {k: (list(v) if isinstance(v, tuple) else (None if v == float("inf") else v))
                 for k, v in asdict(truth_mech).items()}
    truth = {"config": cfg.to_dict(), "twin": twin_dict,
             "small_strain_modulus_pa": truth_mech.E, "twin_dofs": int(twin.model.static.n_free),
             "model_form_differences": tw.model_form_differences(twin),
             "sensor_r0_ohm": r0.tolist(), "markers_reference_m": markers_ref.tolist(),
             "camera_truth": asdict(cam),
             "sessions": session_truth, "wall_s": time.time() - t0}
    effects = ", ".join(cfg.effects) or "none"
    ds.write_dataset(out, {"device": cfg.body, "description": f"synthetic {cfg.body}, effects: {effects}, seed {cfg.seed}"},
                     camera_calibration(cam, cfg), recordings, truth)
    return out


def interpolation_error(cfg: LabConfig, session: str, n_check: int = 6) -> float:
    """Largest marker-position error [m] of the keyframe spline against direct solves halfway
    between keyframes (the cost of solving at keyframe_hz instead of at every frame)."""
    twin = get_twin(twin_truth(cfg))
    i = list(cfg.sessions).index(session)
    loads = session_loads(cfg, session, i)
    sol = solve_session(twin, loads, cfg.keyframe_hz)
    t_k = sol["t"]
    sel = np.linspace(1, len(t_k) - 2, n_check).astype(int)
    t_mid = 0.5 * (t_k[sel] + t_k[sel + 1])
    ref = twin.markers
    spline = _spline(t_k, tw.point_positions(twin, sol["U"], ref), t_mid)
    direct = tw.solve_history(twin, *_twin_loads(twin, loads, t_mid))
    exact = tw.point_positions(twin, direct["U"], ref)
    return float(np.max(np.linalg.norm(spline - exact, axis=-1)))


def record_clip(cfg: LabConfig, out: Path, n_frames: int = 8, session: str = "train") -> Path:
    """A short rendered clip of one session (PNG frames as the camera sees them) with the
    calibration target views, for testing the marker tracker against the twin's truth.

    Writes frame_XX.png (markers + base marker, the body behind them), target_XX.png (tilted
    chessboards), plane.png (the board in the bending plane) and truth.json: true pixel
    centres (n_frames, n_markers + 1, 2) [px], true model positions (x, z) [m], frame times,
    the plane board's origin and axes (which a lab measures), the board geometry."""
    import json
    import shutil
    import tempfile

    import cv2

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: a clip is never overwritten")
    twin = get_twin(twin_truth(cfg))
    i = list(cfg.sessions).index(session)
    loads = session_loads(cfg, session, i)
    sol = solve_session(twin, loads, cfg.keyframe_hz)
    # frames where the body is most bent: spread over the session's largest tip excursions
    ref = np.concatenate([marker_reference(cfg, twin), twin.base[None]], 0)
    t_f = np.linspace(0.1, 0.9, n_frames) * loads.t[-1]
    pos = _spline(sol["t"], tw.point_positions(twin, sol["U"], ref, sol["base_moment"]), t_f)
    cam = cam_mod.default_camera(cfg.rig)
    rng = _rng(cfg, "calib", 1)
    frames = cam_mod.render_clip(cam, pos, rng, base=False, body_band_m=cam_mod.BODY_BAND_M[cfg.body])  # our base point is in pos
    targets = cam_mod.calibration_views(cam, rng)
    plane, origin, axes = cam_mod.plane_view(cam, rng)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for k, im in enumerate(frames):
            cv2.imwrite(str(tmp / f"frame_{k:02d}.png"), im)
        for k, im in enumerate(targets):
            cv2.imwrite(str(tmp / f"target_{k:02d}.png"), im)
        cv2.imwrite(str(tmp / "plane.png"), plane)
        base_first = np.concatenate([pos[:, -1:], pos[:, :-1]], 1)  # base marker first (smallest x)
        # the body moves slightly out of the marker plane (the strip sags ~1 mm across its width
        # under gravity): no single camera sees that, so the tracker's truth is where each
        # marker's ray meets the plane y = 0; the marker's own (x, z) is kept beside it
        centre = -cam.R.T @ np.asarray(cam.tvec)
        s_ray = -centre[1] / (base_first[..., 1] - centre[1])
        in_plane = centre + s_ray[..., None] * (base_first - centre)
        truth = {"rig": cfg.rig, "session": session, "t_s": t_f.tolist(),
                 "pixels_px": cam_mod.project(cam, base_first).tolist(),
                 "positions_xz_m": base_first[..., [0, 2]].tolist(),
                 "in_plane_xz_m": in_plane[..., [0, 2]].tolist(),
                 "out_of_plane_y_m": base_first[..., 1].tolist(),
                 "board": list(cam_mod.BOARD), "square_m": cam_mod.BOARD_SQUARE_M,
                 "plane_origin_m": np.asarray(origin).tolist(), "plane_axes": np.asarray(axes).tolist(),
                 "camera_truth": asdict(cam), "config": cfg.to_dict()}
        (tmp / "truth.json").write_text(json.dumps(truth, indent=1))
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
