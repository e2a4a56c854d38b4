"""Identification (issue 5): shape vectors, the E x scale invariance, the joint loss gradient,
a short joint fit recovering E, resuming from a checkpoint, and fits blind to truth files.

Synthetic recordings here are made with the estimator's own (small) finger model, so the fit
has a known answer."""
import dataclasses
import shutil

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from calibration import chain as ch
from calibration import identify as idf
from calibration import regressors as rg
from calibration.frames import Frames, nominal_shape_vector
from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax.inverse import readout
from fem_jax.model import effector_positions, full_displacement, make_params
from fem_jax.solver import equilibrium

from conftest import tight_chain

E_TRUE = 1.2e6


def test_nominal_shape_vector_matches_the_model(strip):
    """From the marker positions of a bent strip, the shape vector reproduces the model's own
    sensor-point angles (the markers sit over the sensor points)."""
    f = np.zeros(len(strip.static.pad_names))
    dev = dv.load("strip")
    f[-1] = 0.5 * pm.strip_nominal_force()
    res = equilibrium(strip, dv.device_params(strip, dev, forces=f))
    U = full_displacement(strip, res.u)
    markers = np.asarray(effector_positions(strip, U, "markers"))[:, (0, 2)]
    angles = nominal_shape_vector(dev, markers[None])[0]
    true = np.asarray(readout(strip, dv.device_spec(strip, dev, dv.device_params(strip, dev)), U))
    assert np.max(np.abs(angles - true)) < 0.02 * np.max(np.abs(true))


def test_strip_E_and_force_scale_trade_off_exactly(strip):
    est = ch.Estimator(dv.load("strip"), strip, None)
    f = np.linspace(0.2, 1.0, len(strip.static.pad_names)) * pm.strip_nominal_force() / 3
    a, b = idf.strip_invariance_markers(est, f, 30e6, 1.7)
    assert np.max(np.abs(a - b)) < 1e-9 * np.max(np.abs(a))
    a2, _ = idf.strip_invariance_markers(est, f, 1.7 * 30e6, 1.0)  # E alone does change them
    assert np.max(np.abs(a2 - a)) > 1e-4


def _small_finger_data(model, dev, n_sweep=6, n_val=4, seed=0):
    """RigData of the small finger (its model and Device) made by the model at E_TRUE: a pressure
    sweep and an arm session at the pad (pressure 15 kPa), resistances an invertible map of the
    shape vector."""
    spec = dv.device_spec(model, dev, dv.device_params(model, dev, E=E_TRUE), pads=model.static.pad_names[0])
    est = ch.Estimator(dev, model, spec, (0.02,))
    rng = np.random.default_rng(seed)

    def frames(pressures, forces):
        M, Y = [], []
        for p, F in zip(pressures, forces):
            par = make_params(model, E=E_TRUE, pressure=p, forces=np.array([F]), nu=0.45, density=1100.0)
            U = full_displacement(model, equilibrium(model, par).u)
            M.append(np.asarray(effector_positions(model, U, "markers"))[:, (0, 2)])
            Y.append(np.asarray(readout(model, spec, U)))
        n = len(pressures)
        return Frames(np.arange(n) / 30.0, np.zeros((n, 8)), np.array(M), np.asarray(pressures, float),
                      np.asarray(forces, float), np.zeros(n, int), (0.02,)), np.array(Y)

    sweep, y_sweep = frames(np.linspace(4e3, 20e3, n_sweep), np.zeros(n_sweep))
    val, y_val = frames(np.full(n_val, 15e3), np.linspace(0.5, 2.0, n_val))
    B = rng.normal(size=(8, y_val.shape[1]))
    to_R = lambda y: 1e4 * np.exp(0.5 * np.tanh((y - y_sweep[0]) / 1e-3) @ B.T)
    data = idf.RigData(dev, {"sweep": sweep, "val": val, "train": sweep},
                       {"sweep": y_sweep, "val": y_val, "train": y_sweep},
                       {"sweep": to_R(y_sweep), "val": to_R(y_val), "train": to_R(y_sweep)},
                       {"sweep": np.arange(n_sweep), "val": np.arange(n_val), "train": np.arange(n_sweep)})
    reg = rg.init_finger_mlp(jax.random.PRNGKey(1), n_out=y_val.shape[1],
                             norm=rg.fit_normalisation(np.concatenate([data.X["sweep"], data.X["val"]]),
                                                       np.concatenate([y_sweep, y_val])))
    return est, data, reg


@pytest.fixture(scope="module")
def finger_setup(small_finger, small_finger_dev):
    return _small_finger_data(small_finger, small_finger_dev)


def directional_fd_check(loss_eval, unravel, flat, gflat, picks, n_dirs=2, seed=0):
    """Central differences of loss_eval along n_dirs random directions over the picked components
    (log E, log s, weights), each component's step 1e-5 x max(1, |value|) with a random sign and
    size: every component enters each check, so a wrong derivative in any of them shows (unless it
    cancels against another's for these random signs), at n_dirs pairs of evaluations in all."""
    rng = np.random.default_rng(seed)
    for _ in range(n_dirs):
        h = np.array([1e-5 * max(1.0, abs(float(flat[i]))) for i in picks])
        e = jnp.zeros_like(flat).at[np.array(picks)].set(h * rng.choice([-1.0, 1.0], len(picks))
                                                         * rng.uniform(0.5, 1.5, len(picks)))
        fd = (loss_eval(unravel(flat + e)) - loss_eval(unravel(flat - e))) / 2
        analytic = float(gflat @ e)
        scale = float(jnp.abs(gflat * e).sum())
        assert abs(analytic - float(fd)) <= 1e-5 * max(abs(float(fd)), 1e-3 * scale) + 1e-14, (analytic, fd)


def test_joint_loss_gradient_matches_finite_differences(finger_setup):
    est, data, reg = finger_setup
    theta = {"model": ch.model_params(1.4e6, 1.1), "regressor": reg}
    batch = {"regressor": (jnp.asarray(data.X["train"]), jnp.asarray(data.Y["train"])), "sweep": np.array([3]),
             "chain": np.array([2])}

    def loss_eval(th):  # key None: dropout off, a deterministic loss
        return sum(idf.joint_loss_terms(th, est, data, batch, None, {})[0].values())

    g = jax.grad(loss_eval)(theta)
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    gflat, _ = jax.flatten_util.ravel_pytree(g)
    # log E, log s, then regressor weights (after the normalisation, which is data: no gradient)
    off = 2 + jax.flatten_util.ravel_pytree(reg.norm)[0].size
    reg_g = np.abs(np.asarray(gflat[off:]))
    picks = [0, 1] + [off + int(i) for i in np.argsort(reg_g)[-3:]]  # the three most sensitive weights
    directional_fd_check(loss_eval, unravel, flat, gflat, picks)


def test_short_joint_fit_recovers_E_and_resumes(finger_setup, tmp_path):
    est, data, reg = finger_setup
    theta0 = {"model": ch.model_params(1.5e6, 1.0), "regressor": reg}
    opts = idf.JointOptions(steps=24, lr_model=0.03, lr_regressor=1e-3, n_chain=0, n_sweep=3, n_regressor=6,
                            checkpoint_every=4)
    key = jax.random.PRNGKey(0)
    theta, hist = idf.joint_fit(theta0, est, data, opts, key, progress=False)
    E = float(jnp.exp(theta["model"].log_E))
    assert abs(E - E_TRUE) / E_TRUE < 0.03
    assert hist["steps"][-1]["sweep_markers"] < 0.05 * hist["steps"][0]["sweep_markers"]
    # killed after 10 steps, resumed from its checkpoint: the same result
    ck = tmp_path / "fit.ckpt"
    idf.joint_fit(theta0, est, data, opts, key, checkpoint=ck, progress=False, stop_after=10)
    theta_r, hist_r = idf.joint_fit(theta0, est, data, opts, key, checkpoint=ck, progress=False)
    a, _ = jax.flatten_util.ravel_pytree(theta)
    b, _ = jax.flatten_util.ravel_pytree(theta_r)
    assert np.allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12)
    losses = lambda h: [x["total"] for x in h["steps"]]
    assert np.allclose(losses(hist_r), losses(hist), rtol=1e-10) and hist_r["chosen_step"] == hist["chosen_step"]
    # a checkpoint of another fit is refused, not silently resumed
    with pytest.raises(ValueError, match="different fit"):
        idf.joint_fit(theta0, est, data, idf.JointOptions(steps=3), key, checkpoint=ck, progress=False)


def test_joint_fit_returns_the_best_scored_theta_on_held_out_blocks(finger_setup):
    """Validation frames in 2 s blocks alternate between the chain loss and the selection
    score (the blocks must not overlap). With a learning rate that throws E about, the scores
    differ a lot between steps; the fit must return the theta of the lowest one."""
    est, data, reg = finger_setup
    val = data.frames["val"]
    # frames at 0, 1.5, 3, 4.5 s: blocks [0, 2) and [2, 4) s
    data = dataclasses.replace(data, frames={**data.frames, "val": val._replace(t=np.arange(len(val.t)) * 1.5)})
    fit, sel = idf.validation_split(data)
    assert len(fit) and len(sel) and not set(fit) & set(sel)
    assert np.all(np.floor(data.frames["val"].t[sel] / 2.0) % 2 == 1)
    theta0 = {"model": ch.model_params(E_TRUE, 1.0), "regressor": reg}
    opts = idf.JointOptions(steps=2, lr_model=1.0, lr_regressor=0.0, n_chain=1, n_sweep=1, n_regressor=6,
                            checkpoint_every=1, n_select=2)
    theta, hist = idf.joint_fit(theta0, est, data, opts, jax.random.PRNGKey(0), progress=False)
    scores = [x["score"] for x in hist["selection"]]
    assert [x["step"] for x in hist["selection"]] == [0, 1, 2]
    assert max(scores) > 1.5 * min(scores)
    assert hist["chosen_step"] == int(np.argmin(scores))
    assert idf.selection_score(theta, est, data, idf.selection_frames(data, 2)) == pytest.approx(min(scores), rel=1e-9)


def test_fit_is_blind_to_truth_files(tmp_path):
    src = idf.Path(__file__).resolve().parent.parent / "datasets" / "strip_none"
    a, b = tmp_path / "with", tmp_path / "without"
    shutil.copytree(src, a)
    shutil.copytree(src, b)
    (b / "truth.json").unlink()
    fits = []
    for d in (a, b):
        data = idf.prepare(d)
        params, hist = idf.fit_regressor(data, jax.random.PRNGKey(0), steps=20)
        fits.append((jax.flatten_util.ravel_pytree(params)[0], hist))
    assert np.array_equal(np.asarray(fits[0][0]), np.asarray(fits[1][0])) and np.array_equal(fits[0][1], fits[1][1])


def test_only_frames_with_a_known_load_point_enter_the_chain():
    """The strip's recordings are hand pushes (unknown point, no force): none of its frames
    goes through the full chain. The finger's arm frames in contact all have a recorded
    contact point, and its hand pushes (no force recorded) are left out."""
    root = idf.Path(__file__).resolve().parent.parent / "datasets"
    strip = idf.prepare(root / "strip_none")
    assert all(len(idf.known_load_frames(f)) == 0 for f in strip.frames.values())
    finger = idf.prepare(root / "finger_none")
    val = finger.frames["val"]
    k = idf.known_load_frames(val)
    assert len(k) > 0 and np.all(val.pad[k] >= 0) and np.all(val.force[k] > idf.CONTACT_N)
    assert len(idf.known_load_frames(finger.frames["train"])) == 0  # hand pushes, no force-torque sensor
    assert len(k) < len(val.t)  # approach and retract (no contact) are left out


def test_reduced_chain_loss_gradient_matches_finite_differences_and_the_full_chain(finger_setup):
    """The joint loss with its chain frames on the batched reduced chain (every frame in one
    call, gradients by the implicit rule spliced into the eager loss): central differences in
    log E, log s and the most sensitive regressor weights, and the same terms as the full chain
    within the reduced model's error."""
    est, data, reg = finger_setup
    red = ch.reduced_chain(est, ch.model_params(E_TRUE))
    tight = tight_chain(red, 1e-11)   # converged far below the differences' step
    theta = {"model": ch.model_params(1.4e6, 1.1), "regressor": reg}
    chain = np.arange(len(data.frames["val"].t))
    batch = {"regressor": (jnp.asarray(data.X["train"]), jnp.asarray(data.Y["train"])), "sweep": None, "chain": chain}

    def loss_eval(th, r=tight):
        terms, failed = idf.joint_loss_terms(th, est, data, batch, None, {}, r)
        assert not failed
        return sum(terms.values())

    g = jax.grad(loss_eval)(theta)
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    gflat, _ = jax.flatten_util.ravel_pytree(g)
    off = 2 + jax.flatten_util.ravel_pytree(reg.norm)[0].size
    picks = [0, 1] + [off + int(i) for i in np.argsort(np.abs(np.asarray(gflat[off:])))[-3:]]
    directional_fd_check(loss_eval, unravel, flat, gflat, picks)
    full = idf.joint_loss_terms(theta, est, data, batch, None, {})[0]
    reduced = idf.joint_loss_terms(theta, est, data, batch, None, {}, red)[0]
    # the terms are mean squares: their roots are RMS errors, which may differ by the reduced model's own
    # error -- 0.1 % of a marker's distance to the base, 0.5 % of 5 N on the force (in units of FORCE_SCALE)
    rms = lambda t, name: float(jnp.sqrt(t[name]))
    assert abs(rms(reduced, "chain_markers") - rms(full, "chain_markers")) <= 0.1
    assert abs(rms(reduced, "chain_force") - rms(full, "chain_force")) * idf.FORCE_SCALE <= 0.005 * 5.0


def test_force_error_relative_to_each_push_peak():
    from experiments import joint_identification as ji

    # two arm pushes (peaks 5 N and 1 N) on a force sensor reading a 0.1 N bias between them: the
    # recorded contact points (pad) keep them apart, not the contact threshold
    force = np.array([0.1, 2.0, 5.0, 3.0, 0.1, np.nan, 0.5, 1.0, 0.2, 0.1])
    pad = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(ji.push_peaks(force, pad), [5, 5, 5, 5, 5, 1, 1, 1, 1, 1])
    # without arm contacts: runs of frames in contact
    np.testing.assert_array_equal(ji.push_peaks(force, -np.ones(10, int)),
                                  [5, 5, 5, 5, 5, np.nan, 1, 1, 1, 1])
    idx = np.array([2, 3, 7, 8, 9])  # scored frames: the peaks come from every frame, not these
    F_hat = force[idx] + np.array([0.5, -0.3, 0.1, 0.05, 9.0])
    status = np.zeros(5, int)
    err, listed = ji.force_err_of_push_peak(F_hat, status, force, pad, idx)
    assert err == pytest.approx(np.mean([10.0, 6.0, 10.0, 5.0, 900.0]))
    assert listed == [1.0, 5.0]
    status[3] = 1  # a failed frame counts as 100 %, never dropped
    err = ji.force_err_of_push_peak(F_hat, status, force, pad, idx)[0]
    assert err == pytest.approx(np.mean([10.0, 6.0, 10.0, 100.0, 900.0]))
