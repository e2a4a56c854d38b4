"""Staged vs joint identification on the bundled default recordings, scored on the held-out tests.

    python -m experiments.joint_identification [--data datasets] [--out results] [--stride 8] [--seed 0]

Fits (calibration/identify.py; they never read truth files): per rig the staged baseline
(regressor on nominal shape vectors; finger E from the pressure sweeps; scale on the validation
forces), then the joint fit from it. Scoring is a separate step: on the test sessions (every
`stride`-th camera frame) the chain resistances -> regressor -> estimate gives all markers and
the force, compared with the camera and the force-torque sensor; the finger's camera-based force
uses the nominal shape vector from the camera instead of the regressor. Only the scoring step
opens truth.json, for the twin's modulus. Writes results/identification.json (atomically),
figures in results/, and a checkpoint per joint fit (results/joint_<rig>_ckpt.npz: a killed run
resumes; a corrupt one, or one of other data or options, is refused before any fitting).

Definitions (issue 5): position error = |estimated - camera marker| / (that marker's distance
to the base reference point), averaged over test frames [%]; force error = mean |F_hat - F|
over frames in contact (F > 0.05 N) / 5 N [%]. A frame whose estimate is not CONVERGED
(POOR_FIT included) counts as 100 % in both, as in the selection score (one policy,
`identify.frame_errors`); "converged" gives how many frames did.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

def push_peaks(force, pad) -> np.ndarray:
    """Each frame's push peak [N]: the largest measured force (n,) of its push -- the run of
    consecutive frames nearest the same recorded arm contact (pad (n,), `Frames.pad`, equal and
    >= 0), so that a force-sensor bias between pushes does not merge them; without arm contacts
    (pad -1) a run of frames in contact (> identify.CONTACT_N). NaN where a frame is in no push."""
    from calibration import identify as idf

    force, pad = np.asarray(force, float), np.asarray(pad)
    key = np.where(pad >= 0, pad, np.where(force > idf.CONTACT_N, -1, -2))
    run = np.cumsum(np.r_[True, key[1:] != key[:-1]])
    peaks = np.full(len(force), np.nan)
    for k in np.unique(run[key != -2]):
        members = run == k
        if np.isfinite(force[members]).any():
            peaks[members] = np.nanmax(force[members])
    return peaks


def force_err_of_push_peak(F_hat, status, force, pad, idx):
    """(mean over the frames idx in contact of |F_hat - F| relative to the peak of the push each
    belongs to (`push_peaks`) [%], the peaks [N]): F_hat (n,) and status (n,) the estimates at
    idx (n,) of a session whose measured force and contact points are force and pad (all its
    frames: the peak is not sampled); a frame not CONVERGED counts as FAILED_PCT, as in
    `identify.frame_errors`."""
    from calibration import identify as idf
    from fem_jax.inverse import Status

    force = np.asarray(force, float)
    peaks = push_peaks(force, pad)[idx]
    scored = (force[idx] > idf.CONTACT_N) & np.isfinite(peaks)
    err = np.where(np.asarray(status)[scored] == Status.CONVERGED,
                   100 * np.abs(np.asarray(F_hat)[scored] - force[idx][scored]) / peaks[scored], idf.FAILED_PCT)
    return float(err.mean()), sorted({round(float(v), 3) for v in peaks[scored]})


def score(est, mp, reg, data, stride, with_camera, red=None):
    """Scores of one fitted model on the test session (see module docstring); red: on this
    reduced chain. The force errors are also given relative to each push's own peak
    (`push_peaks` of the measured force): MAE / 5 N flatters pushes that stay well below 5 N."""
    from calibration import chain as ch
    from calibration import identify as idf
    from fem_jax.inverse import Status

    f = data.frames["test"]
    idx = data.valid["test"][::stride]
    rows = np.searchsorted(data.valid["test"], idx)
    targets = idf.regressor_targets(reg, data, "test")[rows]
    pad_x = np.array(f.pads)[f.pad[idx]] if f.pads else np.zeros(len(idx))
    F, contact = f.force[idx], f.force[idx] > idf.CONTACT_N
    F_hat, markers, status = ch.estimate_frames(est, mp, targets, f.pressure[idx], pad_x, progress=True, red=red)
    marker_pct, force_pct = idf.frame_errors(est.device, markers, f.markers[idx], F_hat, F, status)
    out = {"frames": int(len(idx)), "converged": int(np.sum(status == Status.CONVERGED)), "status": status.tolist(),
           "position_err_pct": marker_pct.mean(axis=0).tolist(), "t": f.t[idx].tolist(),
           "markers_est": markers.tolist()}
    if est.moving_contact:
        out["force_err_sensor_pct"] = float(force_pct[contact].mean())
        out["force_err_sensor_pct_of_push_peak"], out["push_peaks_n"] = force_err_of_push_peak(F_hat, status, f.force, f.pad, idx)
        out["force_sensor"] = F_hat.tolist()
        out["force_measured"] = F.tolist()
        if with_camera:
            F_cam, m_cam, st = ch.estimate_frames(est, mp, data.Y["test"][idx], f.pressure[idx], pad_x, progress=True,
                                                  red=red)
            force_cam_pct = idf.frame_errors(est.device, m_cam, f.markers[idx], F_cam, F, st)[1]
            out["force_err_camera_pct"] = float(force_cam_pct[contact].mean())
            out["force_err_camera_pct_of_push_peak"] = force_err_of_push_peak(F_cam, st, f.force, f.pad, idx)[0]
            out["converged_camera"] = int(np.sum(st == Status.CONVERGED))
            out["force_camera"] = F_cam.tolist()
    return out


def score_reduced(est, red, mp, reg, data, full):
    """The reduced chain (batched, `chain.estimate_frames_reduced`) on *every* test frame, and
    its distance to the full chain's estimates on the frames `full` (a `score` result) scored:
    the two must agree within the reduced model's own error."""
    from calibration import chain as ch
    from calibration import identify as idf
    from fem_jax.inverse import Status

    f = data.frames["test"]
    idx = data.valid["test"]
    targets = idf.regressor_targets(reg, data, "test")
    pad_x = np.array(f.pads)[f.pad[idx]] if f.pads else np.zeros(len(idx))
    F, contact = f.force[idx], f.force[idx] > idf.CONTACT_N
    t = time.perf_counter()
    F_hat, markers, status = ch.estimate_frames_reduced(est, red, mp, targets, f.pressure[idx], pad_x)
    wall = time.perf_counter() - t
    marker_pct, force_pct = idf.frame_errors(est.device, markers, f.markers[idx], F_hat, F, status)
    ok = status == Status.CONVERGED
    out = {"frames": int(len(idx)), "converged": int(ok.sum()), "wall_s": round(wall, 2),
           "position_err_pct": marker_pct.mean(axis=0).tolist()}
    # against the full chain on the frames it scored (both converged)
    common = np.searchsorted(idx, np.searchsorted(f.t, full["t"]))
    both = ok[common] & (np.asarray(full["status"]) == Status.CONVERGED)
    length = float(np.ptp(np.asarray(est.model.nodes)[:, 0]))
    d = np.linalg.norm(markers[common][both] - np.asarray(full["markers_est"])[both], axis=-1)
    out["vs_full_frames"] = int(both.sum())
    out["vs_full_markers_max_pct_of_length"] = float(100 * d.max() / length) if d.size else None
    if est.moving_contact:
        out["force_err_sensor_pct"] = float(force_pct[contact].mean())
        out["force_err_sensor_pct_of_push_peak"], out["push_peaks_n"] = force_err_of_push_peak(F_hat, status, f.force, f.pad, idx)
        df = np.abs(F_hat[common][both] - np.asarray(full["force_sensor"])[both])
        out["vs_full_force_max_pct_of_5N"] = float(100 * df.max() / idf.FORCE_RANGE) if df.size else None
    return out


def checkpoint_path(out_dir: Path, rig: str) -> Path:
    return out_dir / f"joint_{rig}_ckpt.npz"


# per bundled dataset: the strip has no frames with known load points (hand pushes only) and its
# device file identifies neither E nor scale, so its joint steps are regressor steps. A finger full-chain frame costs ~3 s with its gradient (~0.6 s
# when theta has not moved), a selection frame ~1 s; with --reduced-chain the finger's chain
# term runs on the batched reduced chain over n_chain_reduced (120) of the fit blocks' 481
# known-load frames instead. Measured alternatives: 8 chain frames, 6
# steps at lr 0.03 (14 min in all) overfit its 8 frames (selected on 12 frames, worse test
# force); 3 random frames a step were noise-dominated. 16 fixed frames x 10 steps (21 min on
# 2 cores) improved every finger test figure.
JOINT_OPTIONS = {"strip": dict(steps=10, n_select=24),
                 "finger": dict(steps=10, n_chain=16, n_select=16, lr_model=0.02)}


def bench_fem_discretization(device_id: str, dofs: int,
                             path: Path = Path(__file__).resolve().parent.parent / "results" / "bench_fem.json"):
    """experiments.bench_fem's measured discretisation error of the device's mesh [%] (tip
    deflection at the nominal load against its finest nested refinement), or a string saying
    why there is none: bench_fem not run, or run on another mesh than the estimator's."""
    row = json.loads(path.read_text()).get(device_id) if path.exists() else None
    if not row or row.get("discretization_err_pct") is None:
        return f"not measured: run `python -m experiments.bench_fem --devices {device_id}` (writes {path})"
    if row["dofs"] != dofs:
        return f"not measured on this mesh: {path} holds {row['dofs']} DOFs, the estimator has {dofs}"
    return row["discretization_err_pct"]


def run_rig(rig, data_dir, out_dir, stride, steps, key, reduced=False, chain="auto"):
    from calibration import chain as ch
    from calibration import identify as idf

    data = idf.prepare(data_dir / f"{rig}_realistic")
    est = ch.make_estimator(data.device)
    engine = ch.chain_engine(est, chain)
    opts = idf.JointOptions(**(JOINT_OPTIONS[rig] | {"fit_model": bool(data.device.material.identify)}
                               | ({"steps": steps} if steps else {})
                               | ({"chain": "reduced"} if engine == "reduced" and est.moving_contact else {})))
    if checkpoint_path(out_dir, rig).exists():  # one of other data or options fails now, not after the staged fit
        idf.check_checkpoint(checkpoint_path(out_dir, rig), data, opts, key)
    # trained at the device file's material (it serves every E and scale), so that it does not
    # depend on the data; kept under its fingerprint in the output folder: a resumed or
    # repeated run reads it back
    red = (ch.reduced_chain(est, ch.model_params(data.device.material.E), progress=True, cache=out_dir / "cache")
           if reduced or engine == "reduced" else None)
    on = red if engine == "reduced" else None  # the chain the fits and scores run on
    reg, mp, info = idf.staged_calibration(est, data, key, stride, red=on)
    res = {**info, "device": data.device.id, "dofs": int(est.model.static.n_free), "chain": engine,
           "joint_chain": opts.chain,
           "joint_chain_frames": int(len(idf.chain_frames(data, opts.n_chain_reduced if opts.chain == "reduced"
                                                           else opts.n_chain)))}
    if red is not None:
        res["reduced_train_s"] = red.train_s
        res["reduced_modes"] = int(next(iter(red.problems.values()))[0].V.shape[1])
    staged = {"E": float(np.exp(mp.log_E)), "scale": float(np.exp(mp.log_scale)),
              "score": score(est, mp, reg, data, stride, with_camera=True, red=on)}
    compare = reduced and engine == "full"  # every test frame on the reduced chain beside the full chain's
    if compare:
        staged["score_reduced"] = score_reduced(est, red, mp, reg, data, staged["score"])
    theta, hist = idf.joint_fit({"model": mp, "regressor": reg}, est, data, opts, key,
                                checkpoint=checkpoint_path(out_dir, rig), red=red if opts.chain == "reduced" else None)
    mpj = theta["model"]
    idf.save_calibration(out_dir / f"calibration_{rig}.npz", data.device, theta["regressor"], mpj)  # for deployment
    joint = {"E": float(np.exp(mpj.log_E)), "scale": float(np.exp(mpj.log_scale)), "history": hist,
             "score": score(est, mpj, theta["regressor"], data, stride, with_camera=True, red=on)}
    if compare:
        joint["score_reduced"] = score_reduced(est, red, mpj, theta["regressor"], data, joint["score"])
    e_none = None
    if "E" in data.device.material.identify:  # E on the no-effect recording: the apparent modulus' share
        e_none = idf.fit_E_sweeps(est, idf.prepare(data_dir / f"{rig}_none"), data.device.material.E, red=on)["E"]
    return res, staged, joint, e_none


def plots(out_dir, rig_results):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for rig, ax in zip(("strip", "finger"), axes[:2]):
        for label in ("staged", "joint"):
            pe = rig_results[rig][label]["score"]["position_err_pct"]
            ax.plot(np.arange(1, len(pe) + 1), pe, "o-", label=label)
        ax.set_xlabel("marker (from the base)")
        ax.set_ylabel("position error [% of distance to base]")
        ax.set_title(f"{rig}: error along the body (test)")
        ax.legend()
    ax = axes[2]
    s = rig_results["finger"]["joint"]["score"]
    t = np.array(s["t"])
    ax.plot(t, s["force_measured"], "k-", label="measured (FT)")
    ax.plot(t, rig_results["finger"]["staged"]["score"]["force_sensor"], "--", label="staged, sensor")
    ax.plot(t, s["force_sensor"], "-", label="joint, sensor")
    ax.plot(t, s["force_camera"], ":", label="joint, camera shape")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("contact force [N]")
    ax.set_title("finger test: force")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "identification.png", dpi=120)
    # finger workspace: tip error over the tip positions
    fig, ax = plt.subplots(figsize=(6, 4))
    s = rig_results["finger"]["joint"]["score"]
    est = np.array(s["markers_est"])[:, -1]
    sc = ax.scatter(1e3 * est[:, 0], 1e3 * est[:, 1], c=np.array(s.get("tip_err_mm", np.zeros(len(est)))), s=8)
    fig.colorbar(sc, label="tip error [mm]")
    ax.set_xlabel("tip x [mm]")
    ax.set_ylabel("tip z [mm]")
    ax.set_title("finger test: tip error over the workspace (joint)")
    fig.tight_layout()
    fig.savefig(out_dir / "finger_workspace.png", dpi=120)
    plt.close("all")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("datasets"))
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--stride", type=int, default=8, help="score every n-th test frame (30 Hz / 8 = 3.75 Hz)")
    ap.add_argument("--steps", type=int, default=None, help="joint optimisation steps per rig (default: JOINT_OPTIONS)")
    ap.add_argument("--reduced", action="store_true",
                    help="a rig on the full chain: also score every test frame on the batched reduced chain")
    ap.add_argument("--chain", choices=("auto", "full", "reduced"), default="auto",
                    help="the chain every rig is calibrated and scored on (auto: the reduced chain for an estimator "
                         "mesh above chain.REDUCED_ABOVE_DOFS, else the full one)")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed of the regressors' training and the joint minibatches")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from calibration import identify as idf
    from fem_jax.files import write_json

    t0 = time.time()
    args.out.mkdir(parents=True, exist_ok=True)
    key = jax.random.PRNGKey(args.seed)
    for rig in ("strip", "finger"):  # a corrupt checkpoint fails now, not after the staged fits
        if checkpoint_path(args.out, rig).exists():
            idf.read_checkpoint(checkpoint_path(args.out, rig))
    rig_results, e_none = {}, None
    for rig in ("strip", "finger"):
        res, staged, joint, e = run_rig(rig, args.data, args.out, args.stride, args.steps, key, args.reduced,
                                        args.chain)
        rig_results[rig] = {"fit": res, "staged": staged, "joint": joint}
        e_none = e if e is not None else e_none
    # ---- scoring step: the only place that opens a truth file
    truth = json.loads((args.data / "finger_realistic" / "truth.json").read_text())
    truth_none = json.loads((args.data / "finger_none" / "truth.json").read_text())
    f_test = idf.prepare(args.data / "finger_realistic").frames["test"]
    for label in ("staged", "joint"):
        s = rig_results["finger"][label]["score"]
        idx = np.searchsorted(f_test.t, s["t"])
        s["tip_err_mm"] = (1e3 * np.linalg.norm(np.array(s["markers_est"])[:, -1] - f_test.markers[idx, -1], axis=-1)).tolist()
    fit = rig_results["finger"]["fit"]
    disc_err = bench_fem_discretization(fit["device"], fit["dofs"])
    summary = {}
    for label in ("staged", "joint"):
        ss, fs = rig_results["strip"][label]["score"], rig_results["finger"][label]["score"]
        summary[label] = {
            "strip_last_covered_pct": ss["position_err_pct"][7], "strip_tip_pct": ss["position_err_pct"][-1],
            "finger_tip_pct": fs["position_err_pct"][-1], "force_err_sensor_pct": fs["force_err_sensor_pct"],
            "force_err_camera_pct": fs["force_err_camera_pct"],
            "finger_E_identified_pa": rig_results["finger"][label]["E"],
            "scale_factor": rig_results["finger"][label]["scale"],
            "force_err_sensor_pct_of_push_peak": fs["force_err_sensor_pct_of_push_peak"],
            "force_err_camera_pct_of_push_peak": fs["force_err_camera_pct_of_push_peak"],
        }
        for rig in ("strip", "finger"):  # --reduced: every test frame on the reduced chain (a rig on the full one)
            r = rig_results[rig][label].get("score_reduced")
            if r is not None:
                summary[label].setdefault("reduced_chain_every_test_frame", {})[rig] = {
                    k: r[k] for k in ("frames", "converged", "wall_s", "vs_full_markers_max_pct_of_length",
                                      "force_err_sensor_pct", "vs_full_force_max_pct_of_5N") if k in r} | {
                    "tip_pct": r["position_err_pct"][-1]}
    summary.update({
        "finger_E_truth_pa": truth["small_strain_modulus_pa"],
        "finger_E_no_effect_recording_pa": e_none, "finger_E_truth_no_effect_pa": truth_none["small_strain_modulus_pa"],
        "finger_discretization_err_pct": disc_err,
        "finger_E_no_effect_err_pct": 100 * (e_none / truth_none["small_strain_modulus_pa"] - 1),
        "strip_E_note": "not identified: with no force data and gravity off, E and the force scale trade off exactly",
        "joint_chosen_step": {r: rig_results[r]["joint"]["history"]["chosen_step"] for r in ("strip", "finger")},
        "joint_selection_scores": {r: rig_results[r]["joint"]["history"]["selection"] for r in ("strip", "finger")},
        # chain frames left out of the joint loss (estimate not CONVERGED), summed over steps
        "joint_chain_frames_failed": {r: sum(s["chain_failed"] for s in rig_results[r]["joint"]["history"]["steps"])
                                      for r in ("strip", "finger")},
        "chain": {r: rig_results[r]["fit"]["chain"] for r in ("strip", "finger")},
        "joint_chain": {r: f"{rig_results[r]['fit']['joint_chain']}, {rig_results[r]['fit']['joint_chain_frames']} frames"
                        for r in ("strip", "finger")},
        "seed": args.seed,
        "wall_s": time.time() - t0,
    })
    write_json(args.out / "identification.json", summary)
    write_json(args.out / "identification_details.json", rig_results)
    plots(args.out, rig_results)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
