"""The reduced chain of calibration (`chain.reduced_chain`, `estimate_frames_reduced`): the same
estimates as the full chain within the reduced model's error, per frame, at another material
than it was trained at, and the same forward markers (with the implicit d/d log E); frames at a contact point it has no problem for are refused; and the
seed-spread statistics of experiments.seed_spread."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibration import chain as ch
from experiments import seed_spread as ss
from fem_jax import devices as dv
from fem_jax.inverse import Status, readout
from fem_jax.model import full_displacement, make_params
from fem_jax.solver import equilibrium


def test_reduced_chain_matches_the_full_chain(small_finger, small_finger_dev, tmp_path):
    model, mat = small_finger, small_finger_dev.material
    spec = dv.device_spec(model, small_finger_dev, dv.device_params(model, small_finger_dev), pads=model.static.pad_names[0])
    est = ch.Estimator(small_finger_dev, model, spec, (0.02,))
    red = ch.reduced_chain(est, ch.model_params(mat.E), cache=tmp_path)
    # kept under its fingerprint: read back, not retrained
    again = ch.reduced_chain(est, ch.model_params(mat.E), cache=tmp_path)
    assert len(list(tmp_path.glob("chain_finger_small_*.npz"))) == 1
    for (a, _), (b, _) in zip(red.problems.values(), again.problems.values()):
        assert np.array_equal(np.asarray(a.V), np.asarray(b.V)) and np.array_equal(np.asarray(a.snap_q), np.asarray(b.snap_q))
    assert again.train_s < 0.5 * red.train_s
    mp = ch.model_params(1.2 * mat.E, 0.9)  # not the training material
    pressures, forces = np.array([0.0, 8e3, 15e3, 20e3]), np.array([1.0, 0.0, 2.0, 3.5])
    targets = []
    for p, F in zip(pressures, forces):
        par = make_params(model, E=1.2 * mat.E, nu=mat.nu, scale=0.9, pressure=p,
                          forces=np.array([F]), density=1100.0)
        targets.append(np.asarray(readout(model, spec, full_displacement(model, equilibrium(model, par).u))))
    pad_x = np.full(4, 0.02)
    F_red, m_red, st_red = ch.estimate_frames_reduced(est, red, mp, np.array(targets), pressures, pad_x)
    F_full, m_full, st_full = ch.estimate_frames(est, mp, np.array(targets), pressures, pad_x)
    assert np.all(st_red == Status.CONVERGED) and np.all(st_full == Status.CONVERGED)
    assert np.all(np.abs(F_red - F_full) < 0.02 * 5.0)  # within 2 % of the 5 N range
    assert np.abs(m_red - m_full).max() < 1e-3 * 0.04  # 0.1 % of the length
    assert np.abs(F_full - forces).max() < 1e-3  # and the full chain recovers the truth
    with pytest.raises(ValueError, match="no reduced problem for the contact point of 1 frame"):
        ch.estimate_frames_reduced(est, red, mp, np.array(targets[:1]), pressures[:1], np.array([0.03]))
    # a frame without contact (NaN: a pressure sweep) is estimated on the first point's problem:
    # the same estimate as at that point, its pad force ~0 for the pressure-only frames
    F_nan, m_nan, st_nan = ch.estimate_frames_reduced(est, red, mp, np.array(targets), pressures, np.full(4, np.nan))
    assert np.array_equal(st_nan, st_red) and np.allclose(F_nan, F_red) and np.allclose(m_nan, m_red)
    assert abs(F_nan[1]) < 0.02 * 5.0
    two = ch.ReducedChain({0.02: None, 0.04: None}, 0.0)
    groups = ch.contact_groups(est, two, np.array([0.04, np.nan, 0.02, np.nan]), 4)
    assert [(x, g.tolist()) for x, g in groups] == [(0.02, [1, 2, 3]), (0.04, [0])]
    # the forward model at a pressure (the E fit's): the full one's markers, and d/d log E by
    # the implicit derivative equal to central differences of the reduced forward model
    for p in (8e3, 18e3):
        m_r, res = ch.forward_markers(est, mp, p, red=red)
        m_f, _ = ch.forward_markers(est, mp, p)
        assert bool(res.converged) and np.abs(np.asarray(m_r) - np.asarray(m_f)).max() < 1e-3 * 0.04
    fwd = lambda le: ch.forward_markers(est, ch.ModelParams(le, mp.log_scale), 15e3, red=red)[0]
    _, dm = jax.jvp(fwd, (mp.log_E,), (jnp.asarray(1.0),))
    h = 1e-5
    fd = (fwd(mp.log_E + h) - fwd(mp.log_E - h)) / (2 * h)
    assert np.abs(np.asarray(dm)).max() > 1e-4  # the markers move with E: a real derivative
    np.testing.assert_allclose(np.asarray(dm), np.asarray(fd), rtol=1e-5, atol=1e-9)
    # one chain call for both engines: red given runs the reduced one
    F_again = ch.estimate_frames(est, mp, np.array(targets), pressures, pad_x, red=red)[0]
    np.testing.assert_array_equal(F_again, F_red)


def test_seed_spread_statistics():
    runs = [{"staged": {k: 1.0 + i for k in ss.FIGURES}, "joint": {k: 0.5 + 2 * i for k in ss.FIGURES}} for i in range(3)]
    out = ss.spread(runs)["finger_tip_pct"]
    assert out["staged"]["mean"] == pytest.approx(2.0) and out["staged"]["sd"] == pytest.approx(1.0)
    assert out["joint"]["mean"] == pytest.approx(2.5) and out["joint"]["sd"] == pytest.approx(2.0)
    # paired: joint - staged = -0.5, 0.5, 1.5
    assert out["joint_minus_staged"]["mean"] == pytest.approx(0.5) and out["joint_minus_staged"]["sd"] == pytest.approx(1.0)
