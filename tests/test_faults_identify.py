"""No confident wrong answers from the fits (issue 14): interrupted and corrupted joint fits,
non-finite data, and frames whose estimate failed.

- a killed joint fit resumes in a new process, though the staged E it starts from differs
  between processes in the ~10th digit (sparse solves are not bit-reproducible);
- checkpoints are data only (no pickle) with a checksum: a crafted, bit-flipped or truncated
  file is refused before any work, with the file named;
- every fit refuses NaN inputs with an error naming the session and frames;
- chain frames whose estimate is not CONVERGED are left out of the joint loss and counted;
  scores count them as failed (one policy, `identify.frame_errors`).

Most tests use a FEM-free finger RigData and a regressor-only joint fit (no estimator is
touched, `est=None`); the resume across processes and the chain masking use the small finger.
Run as a script, this file is the worker process of the resume test."""
import argparse
import dataclasses
import pathlib
import pickle
import re
import subprocess
import sys

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from calibration import chain as ch
from calibration import identify as idf
from calibration import regressors as rg
from calibration.frames import Frames
from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax.inverse import Status

E_START = 1.5e6  # [Pa]
# the staged E of two processes differed by this (1199985.38... vs ...657 Pa)
E_PROCESS_NOISE = 2.2e-10


# ---------------------------------------------------------------- FEM-free data


def _fake_finger(n=24, seed=0, sessions=("train", "sweep", "val")) -> idf.RigData:
    """A finger RigData of random frames, nothing from a model: for the data checks and the
    regressor-only joint fits."""
    rng = np.random.default_rng(seed)
    names, sessions = sessions, {}
    for s in names:
        R = 1e4 * np.exp(0.3 * rng.normal(size=(n, 8)))
        force = np.where(np.arange(n) % 3 == 0, 0.0, rng.uniform(0.5, 2.0, n)) if s == "val" else np.zeros(n)
        f = Frames(np.arange(n) / 30.0, R, rng.normal(0.03, 0.01, (n, 8, 2)), np.linspace(1e3, 2e3, n), force,
                   np.zeros(n, int), (0.02,))
        sessions[s] = (f, 0.03 + 0.01 * np.tanh(np.log(R / 1e4) @ rng.normal(size=(8, 16))))
    return idf.RigData(dv.load("finger"), {s: f for s, (f, _) in sessions.items()}, {s: y for s, (_, y) in sessions.items()},
                       {s: f.resistance for s, (f, _) in sessions.items()}, {s: np.arange(n) for s in sessions})


def _with(data: idf.RigData, session: str, **fields) -> idf.RigData:
    """A copy of data with a session's arrays replaced: X=..., Y=... or a Frames field."""
    frames, Y, X = dict(data.frames), dict(data.Y), dict(data.X)
    Y[session], X[session] = fields.pop("Y", Y[session]), fields.pop("X", X[session])
    frames[session] = frames[session]._replace(**fields)
    return dataclasses.replace(data, frames=frames, Y=Y, X=X)


def _theta0(data: idf.RigData, E=E_START):
    x, y = idf.training_set(data)
    reg = rg.init_finger_mlp(jax.random.PRNGKey(1), n_out=y.shape[1], norm=rg.fit_normalisation(x, y))
    return {"model": ch.model_params(E, 1.0), "regressor": reg}


# the regressor's targets only: no sweep, chain or selection frame, so no estimator is used
REGRESSOR_ONLY = idf.JointOptions(steps=4, lr_regressor=1e-3, n_chain=0, n_sweep=0, n_regressor=8,
                                  checkpoint_every=2, n_select=0)
KEY = jax.random.PRNGKey(0)


def _flat(theta):
    return np.asarray(jax.flatten_util.ravel_pytree(theta)[0])


@pytest.fixture(scope="module")
def fake():
    return _fake_finger()


@pytest.fixture(scope="module")
def fake_fit():
    """Data of the checkpoint tests: no sweep session (the joint fit has the regressor's terms only)."""
    return _fake_finger(sessions=("train", "val"))


@pytest.fixture
def checkpoint(fake_fit, tmp_path):
    """A checkpoint of a regressor-only joint fit killed after 1 step."""
    ck = tmp_path / "joint.ckpt.npz"
    idf.joint_fit(_theta0(fake_fit), None, fake_fit, REGRESSOR_ONLY, KEY, checkpoint=ck, progress=False, stop_after=1)
    return ck


# ---------------------------------------------------------------- checkpoints


def test_checkpoint_is_data_only_and_resumes_to_the_same_result(fake_fit, checkpoint):
    with np.load(checkpoint, allow_pickle=False) as z:  # no pickled entry
        assert all(z[k].dtype != object for k in z.files)
    theta, hist = idf.joint_fit(_theta0(fake_fit), None, fake_fit, REGRESSOR_ONLY, KEY, progress=False)
    theta_r, hist_r = idf.joint_fit(_theta0(fake_fit), None, fake_fit, REGRESSOR_ONLY, KEY, checkpoint=checkpoint,
                                    progress=False)
    np.testing.assert_array_equal(_flat(theta_r), _flat(theta))
    assert [s["total"] for s in hist_r["steps"]] == [s["total"] for s in hist["steps"]]


class _RunsCode:
    """A pickle that creates a file when loaded: what a crafted checkpoint could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def test_crafted_pickle_checkpoint_is_refused_without_running_code(fake_fit, tmp_path):
    ck, marker = tmp_path / "joint.ckpt.npz", tmp_path / "code_ran"
    ck.write_bytes(pickle.dumps({"fingerprint": _RunsCode(marker)}))
    with pytest.raises(idf.CheckpointError, match=re.escape(str(ck))):
        idf.joint_fit(_theta0(fake_fit), None, fake_fit, REGRESSOR_ONLY, KEY, checkpoint=ck, progress=False)
    assert not marker.exists()


def test_flipped_bit_in_a_checkpoint_is_refused_with_the_file_named(fake_fit, checkpoint):
    good = checkpoint.read_bytes()
    clean_meta, clean = idf.read_checkpoint(checkpoint)
    # a bit of a regressor weight (its exponent: the resumed fit would go to NaN)
    w = np.asarray(_theta0(fake_fit)["regressor"].layers[0].w)
    at = good.index(next(a for a in clean.values() if a.shape == w.shape).tobytes()) + 7
    bad = bytearray(good)
    bad[at] ^= 0x40
    checkpoint.write_bytes(bytes(bad))
    with pytest.raises(idf.CheckpointError, match=re.escape(str(checkpoint))):
        idf.joint_fit(_theta0(fake_fit), None, fake_fit, REGRESSOR_ONLY, KEY, checkpoint=checkpoint, progress=False)
    # one byte anywhere: refused with the file named, or (zip header fields that no reader
    # uses, ~6 % of the bytes) read back exactly as written -- never anything else
    refused = 0
    for pos in range(0, len(good), 41):
        bad = bytearray(good)
        bad[pos] ^= 0x40
        checkpoint.write_bytes(bytes(bad))
        try:
            meta, arrays = idf.read_checkpoint(checkpoint)
        except idf.CheckpointError as e:
            assert str(checkpoint) in str(e)
            refused += 1
            continue
        assert meta == clean_meta and arrays.keys() == clean.keys()
        assert all(np.array_equal(arrays[k], clean[k]) and arrays[k].dtype == clean[k].dtype for k in clean)
    assert refused > 0.9 * len(range(0, len(good), 41))


def test_truncated_checkpoint_is_refused_with_the_file_named(fake_fit, checkpoint):
    good = checkpoint.read_bytes()
    for n in (0, 100, len(good) // 2, len(good) - 1):
        checkpoint.write_bytes(good[:n])
        with pytest.raises(idf.CheckpointError, match=re.escape(str(checkpoint))):
            idf.joint_fit(_theta0(fake_fit), None, fake_fit, REGRESSOR_ONLY, KEY, checkpoint=checkpoint, progress=False)


def test_checkpoint_of_another_fit_is_refused_and_a_start_within_tolerance_resumes(fake_fit, checkpoint):
    run = lambda data, theta0, opts=REGRESSOR_ONLY, key=KEY: idf.joint_fit(  # noqa: E731
        theta0, None, data, opts, key, checkpoint=checkpoint, progress=False)
    x = fake_fit.X["train"].copy()
    x[5, 2] *= 1.001
    for why, args in [("data", (_with(fake_fit, "train", X=x), _theta0(fake_fit))),
                      ("options", (fake_fit, _theta0(fake_fit), dataclasses.replace(REGRESSOR_ONLY, steps=3))),
                      ("key", (fake_fit, _theta0(fake_fit), REGRESSOR_ONLY, jax.random.PRNGKey(1))),
                      ("start", (fake_fit, _theta0(fake_fit, E=E_START * 1.001)))]:
        with pytest.raises(idf.CheckpointError, match=f"{re.escape(str(checkpoint))}.*different fit.*{why}"):
            run(*args)
    # the staged E of another process: the same fit, resumed
    theta, hist = run(fake_fit, _theta0(fake_fit, E=E_START * (1 + E_PROCESS_NOISE)))
    assert len(hist["steps"]) == REGRESSOR_ONLY.steps


# ---------------------------------------------------------------- NaN data in every fit


def test_regressor_training_refuses_nan_samples_and_divergence(fake):
    x, y = idf.training_set(fake)
    params = _theta0(fake)["regressor"]
    y_bad = y.copy()
    y_bad[7, 3] = np.nan
    with pytest.raises(ValueError, match=r"non-finite .* samples \[7\]"):
        rg.fit(params, x, y_bad, steps=2, lr=1e-3, batch=8, key=KEY)
    x_bad = x.copy()
    x_bad[[2, 9], 0] = np.nan
    with pytest.raises(ValueError, match=r"samples \[2, 9\]"):
        rg.fit(params, x_bad, y, steps=2, lr=1e-3, batch=8, key=KEY)
    with pytest.raises(ValueError, match="non-finite training loss"):
        rg.fit(params, x, y, steps=3, lr=1e300, batch=8, key=KEY)
    with pytest.raises(ValueError, match=r"samples \[7\]"):
        rg.fit_normalisation(x, y_bad)


def test_every_fit_names_the_session_and_frames_of_nan_data(fake):
    y = fake.Y["train"].copy()
    y[4, 0] = np.nan
    with pytest.raises(idf.FitError, match=r"session 'train' at frames \[4\]"):
        idf.fit_regressor(_with(fake, "train", Y=y), KEY, steps=2)
    m = fake.frames["sweep"].markers.copy()
    m[:, 1] = np.nan  # every frame: whichever the fit picks
    with pytest.raises(idf.FitError, match=r"fit_E_sweeps.*session 'sweep' at frames \[\d+"):
        idf.fit_E_sweeps(None, _with(fake, "sweep", markers=m), E_START)  # refused before any solve
    p = fake.frames["sweep"].pressure.copy()
    p[3] = np.nan
    with pytest.raises(idf.FitError, match=r"session 'sweep' at frames \[3\]"):
        idf.fit_E_sweeps(None, _with(fake, "sweep", pressure=p), E_START)
    idx = np.array([1, 2, 4])
    targets = fake.Y["val"][idx].copy()
    targets[1, 5] = np.nan
    with pytest.raises(idf.FitError, match=r"fit_scale.*session 'val' at frames \[2\]"):
        idf.fit_scale(None, _theta0(fake)["model"], targets, fake.frames["val"], idx)
    with pytest.raises(idf.FitError, match=r"session 'train' at frames \[4\]"):
        idf.joint_fit(_theta0(fake), None, _with(fake, "train", Y=y), REGRESSOR_ONLY, KEY, progress=False)


# ---------------------------------------------------------------- failed estimates


def test_frame_errors_count_failed_frames_as_failed():
    finger = dv.load("finger")
    rig_base = np.array([0.0, pm.FingerGeometry().base_thickness / 2])
    cam = rig_base + np.array([[[0.01, 0.0], [0.02, 0.0]]] * 3)
    est = cam + np.array([0.0001, 0.0])
    status = np.array([Status.CONVERGED, Status.POOR_FIT, Status.BAD_INPUT])
    m, f = idf.frame_errors(finger, est, cam, np.array([1.0, 1.0, np.nan]), np.array([1.1, 1.0, 1.0]), status)
    np.testing.assert_allclose(m[0], [1.0, 0.5])
    np.testing.assert_allclose(f, [2.0, idf.FAILED_PCT, idf.FAILED_PCT])  # 0.1 N of 5 N; failed: 100 %
    assert np.all(m[1:] == idf.FAILED_PCT)


@pytest.fixture(scope="module")
def small_setup(small_finger, small_finger_dev):
    from test_identify import _small_finger_data
    return _small_finger_data(small_finger, small_finger_dev)


def test_chain_frames_that_fail_are_left_out_and_counted(small_setup):
    """A NaN resistance makes a NaN target: the estimate's status is BAD_INPUT and its
    lam = [p, 0] must not enter the chain terms."""
    est, data, reg = small_setup
    X = data.X["val"].copy()
    X[1, 0] = np.nan
    data = _with(data, "val", X=X)
    theta = {"model": ch.model_params(1.3e6, 1.0), "regressor": reg}
    batch = lambda chain: {"regressor": (jnp.asarray(data.X["train"]), jnp.asarray(data.Y["train"])),  # noqa: E731
                           "sweep": None, "chain": np.array(chain)}
    terms, failed = idf.joint_loss_terms(theta, est, data, batch([1, 2]), None, {})
    terms_2, failed_2 = idf.joint_loss_terms(theta, est, data, batch([2]), None, {})
    assert failed == {1: Status.BAD_INPUT} and failed_2 == {}
    for k in ("chain_markers", "chain_force"):
        assert float(terms[k]) == pytest.approx(float(terms_2[k]), rel=1e-9)
    with pytest.raises(idf.FitError, match=r"no chain frame estimated: session 'val', frames \[1\].*BAD_INPUT"):
        idf.joint_loss_terms(theta, est, data, batch([1]), None, {})


# ---------------------------------------------------------------- a killed fit, resumed in a new process

# tiny: one sweep frame a step through the small finger's forward model, no chain frame
RESUME_OPTIONS = idf.JointOptions(steps=3, lr_model=0.03, lr_regressor=1e-3, n_chain=0, n_sweep=1, n_regressor=6,
                                  checkpoint_every=1, n_select=0)


def _save_setup(path, data: idf.RigData, reg):
    arrays = {"reg": np.asarray(jax.flatten_util.ravel_pytree(reg)[0])}
    for s, f in data.frames.items():
        arrays |= {f"{s}.{name}": np.asarray(a) for name, a in zip(f._fields, f)}
        arrays |= {f"{s}.Y": data.Y[s], f"{s}.X": data.X[s], f"{s}.valid": data.valid[s]}
    np.savez(path, **arrays)


def _load_setup(path):
    z = np.load(path, allow_pickle=False)
    sessions = sorted({k.split(".")[0] for k in z.files if "." in k})
    frames = {s: Frames(*[z[f"{s}.{n}"] for n in Frames._fields[:-1]], tuple(z[f"{s}.pads"].tolist()))
              for s in sessions}
    get = lambda field: {s: z[f"{s}.{field}"] for s in sessions}  # noqa: E731
    from conftest import small_finger_device  # the device the setup was made for
    data = idf.RigData(small_finger_device(), frames, get("Y"), get("X"), get("valid"))
    template = rg.init_finger_mlp(jax.random.PRNGKey(1), n_out=data.Y["val"].shape[1])
    return data, jax.flatten_util.ravel_pytree(template)[1](jnp.asarray(z["reg"]))


def _worker(argv):
    """One process of the resume test: the joint fit of the saved setup from E_START x (1 +
    rel_E), with a checkpoint; writes theta and the step losses."""
    ap = argparse.ArgumentParser()
    ap.add_argument("setup")
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--rel-E", type=float, default=0.0)
    ap.add_argument("--stop-after", type=int, default=None)
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    data, reg = _load_setup(a.setup)
    dev = data.device  # the worker process builds its own
    est = ch.Estimator(dev, dv.device_model(dev), None, (0.02,))  # forward model only: no spec
    theta0 = {"model": ch.model_params(E_START * (1 + a.rel_E), 1.0), "regressor": reg}
    theta, hist = idf.joint_fit(theta0, est, data, RESUME_OPTIONS, KEY, checkpoint=pathlib.Path(a.checkpoint),
                                progress=False, stop_after=a.stop_after)
    np.savez(a.out, theta=_flat(theta), losses=[s["total"] for s in hist["steps"]])


def test_killed_finger_fit_resumes_in_a_new_process(small_setup, small_finger, small_finger_dev, tmp_path):
    """Process 1 runs 2 of 3 steps and stops with its checkpoint; process 2 starts from an E
    that differs in the 10th digit (as two processes' staged E do) and must resume, not
    refuse and not restart, to the uninterrupted run's result."""
    _, data, reg = small_setup
    setup, ck = tmp_path / "setup.npz", tmp_path / "joint.ckpt.npz"
    _save_setup(setup, data, reg)
    worker = lambda out, *args: subprocess.run(  # noqa: E731
        [sys.executable, __file__, str(setup), str(ck), str(tmp_path / out), *args],
        capture_output=True, text=True, timeout=600)
    p1 = worker("p1.npz", "--stop-after", "2")
    assert p1.returncode == 0, p1.stderr[-3000:]
    p2 = worker("p2.npz", "--rel-E", str(E_PROCESS_NOISE))
    assert p2.returncode == 0, p2.stderr[-3000:]
    r1, r2 = np.load(tmp_path / "p1.npz"), np.load(tmp_path / "p2.npz")
    # resumed: process 2's first two steps are process 1's, bit for bit (recomputed from its
    # own start they would differ), and it completed
    assert len(r1["losses"]) == 2 and len(r2["losses"]) == 3
    np.testing.assert_array_equal(r2["losses"][:2], r1["losses"])
    # the result of the uninterrupted fit (sparse solves differ between processes in the last digits)
    est = ch.Estimator(small_finger_dev, small_finger, None, (0.02,))
    theta0 = {"model": ch.model_params(E_START, 1.0), "regressor": reg}
    theta, hist = idf.joint_fit(theta0, est, data, RESUME_OPTIONS, KEY, progress=False)
    np.testing.assert_allclose(r2["theta"], _flat(theta), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(r2["losses"], [s["total"] for s in hist["steps"]], rtol=1e-8)


if __name__ == "__main__":
    _worker(sys.argv[1:])
