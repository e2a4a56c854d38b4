"""No confident wrong answers from the estimator and its inputs (issue 14): impossible targets get
their own status, out-of-range measurements and non-physical or malformed inputs are refused with
errors that name them, broken meshes and lab configs are caught before they are used."""
import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from calibration import chain as ch
from experiments.lab import config as lc
from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax import inverse as inv
from fem_jax.mesh import MeshError, check_mesh


@pytest.fixture(scope="module")
def finger_case(small_finger, small_finger_dev):
    p = fj.make_params(small_finger, E=1.37e6, nu=0.45, density=1100.0)
    spec = dv.device_spec(small_finger, small_finger_dev, p, pads="x20mm")
    return small_finger, p, spec


def _readout_of(model, spec, params):
    res, U = fj.solve_full(model, params)
    assert bool(res.converged)
    return np.asarray(inv.readout(model, spec, U))


def _rms(e):
    return float(np.sqrt(np.mean(np.asarray(e) ** 2)))


def test_impossible_targets_are_poor_fits_not_converged(finger_case):
    model, p, spec = finger_case
    target = _readout_of(model, spec, p._replace(pressure=jnp.asarray(5e3), forces=jnp.array([1.0])))
    # the whole sensed shape moved 5 cm: no pressure/force makes it
    moved = target + 0.05
    est = inv.estimate(model, spec, p, moved, [5e3])
    assert int(est.status) == inv.Status.POOR_FIT
    assert _rms(est.effector_residual) > spec.poor_fit_factor * spec.noise
    # a shape that needs 5x the force bound: the force sits at its bound and the residual is large
    target = _readout_of(model, spec, p._replace(pressure=jnp.asarray(5e3), forces=jnp.array([5 * pm.FINGER_MAX_FORCE])))
    est = inv.estimate(model, spec, p, target, [5e3])
    assert np.isclose(float(est.lam[1]), pm.FINGER_MAX_FORCE)
    assert int(est.status) == inv.Status.POOR_FIT
    # differentiable_estimate exposes the same status to its callers
    _, _, res = inv.differentiable_estimate(model, spec, p, jnp.asarray(moved), jnp.asarray([5e3]))
    assert int(res.status) == inv.Status.POOR_FIT


def test_noisy_reachable_targets_and_the_zero_force_bound_stay_converged(finger_case):
    model, p, spec = finger_case
    rng = np.random.default_rng(0)
    # in contact, with readout noise at the spec's level: an estimate, not a poor fit
    target = _readout_of(model, spec, p._replace(pressure=jnp.asarray(8e3), forces=jnp.array([2.0])))
    est = inv.estimate(model, spec, p, target + spec.noise * rng.standard_normal(target.shape), [8e3])
    assert int(est.status) == inv.Status.CONVERGED
    # no contact: the force sits at its lower bound 0 -- normal, not a failure
    target = _readout_of(model, spec, p._replace(pressure=jnp.asarray(8e3), forces=jnp.array([0.0])))
    est = inv.estimate(model, spec, p, target - 0.3 * spec.noise, [8e3])
    assert float(est.lam[1]) == pytest.approx(0.0, abs=1e-9)
    assert int(est.status) == inv.Status.CONVERGED


def test_the_poor_fit_threshold_follows_the_noise(finger_case):
    model, p, spec = finger_case
    target = _readout_of(model, spec, p._replace(pressure=jnp.asarray(5e3), forces=jnp.array([1.0]))) + 2e-3
    loose = inv.estimate(model, dataclasses.replace(spec, noise=1e-2), p, target, [5e3])
    tight = inv.estimate(model, dataclasses.replace(spec, noise=1e-5), p, target, [5e3])
    assert int(loose.status) == inv.Status.CONVERGED and int(tight.status) == inv.Status.POOR_FIT
    np.testing.assert_allclose(np.asarray(loose.lam), np.asarray(tight.lam))  # the estimate itself is the same


def test_status_names_and_noise_estimate():
    assert inv.Status(inv.POOR_FIT) is inv.Status.POOR_FIT
    assert set(inv.STATUS_NAMES) == {int(s) for s in inv.Status}
    e = np.array([[1e-3, -1e-3], [2e-3, 2e-3], [np.nan, 0.0], [1.0, 1.0]])  # one NaN frame, one outlier
    assert inv.residual_noise(e) == pytest.approx(2e-3)
    with pytest.raises(ValueError, match="shape"):
        inv.residual_noise(np.zeros(3))
    with pytest.raises(ValueError, match="no finite"):
        inv.residual_noise(np.full((2, 2), np.nan))


def test_noise_is_required_and_positive(finger_case, small_finger_dev):
    model, p, _ = finger_case
    with pytest.raises(TypeError, match="noise"):
        inv.make_spec(model, p, ("pressure", "x20mm"), (True, False), (0, 0), (1e4, 5.0), "sensor", "positions")
    with pytest.raises(ValueError, match="readout noise must be a positive"):
        dv.device_spec(model, small_finger_dev, p, pads="x20mm", noise=-1.0)


def test_malformed_inputs_name_the_problem(finger_case, strip):
    model, p, spec = finger_case
    m = 2 * len(model.static.mesh.point_sets["sensor"])
    with pytest.raises(ValueError, match="targets must be numbers"):
        inv.estimate(model, spec, p, ["a"] * m, [1e3])
    with pytest.raises(ValueError, match="known actuation is None"):
        inv.estimate(model, spec, p, np.zeros(m), None)
    with pytest.raises(ValueError, match="previous must be an EstimateResult"):
        inv.estimate(model, spec, p, np.zeros(m), [1e3], previous=(np.zeros(3), np.zeros(2)))
    ps = fj.make_params(strip, E=30e6, nu=0.45, density=1100.0)
    other = inv.estimate(strip, dv.device_spec(strip, dv.load("strip"), ps), ps, np.zeros(len(strip.static.mesh.point_sets["sensor"])))
    with pytest.raises(ValueError, match="previous is from another model"):
        inv.estimate(model, spec, p, np.zeros(m), [1e3], previous=other)


def test_measured_pressure_out_of_range_is_bad_input_not_clipped(finger_case, small_finger_dev):
    model, p, spec = finger_case
    est = ch.Estimator(small_finger_dev, model, spec, (0.02,))
    hi = spec.upper[0]
    # sensor noise at the ends of the range is clipped into it ...
    np.testing.assert_allclose(ch.measured_pressure(est, [-10.0, 0.5 * hi, hi + 5.0]), [0.0, 0.5 * hi, hi])
    # ... a reading far outside it is refused, naming the frame
    for bad in (1e6, -5e6, np.nan):
        with pytest.raises(ValueError, match=r"measured pressure outside .* first frame 1"):
            ch.measured_pressure(est, [100.0, bad, 200.0])
    with pytest.raises(ValueError, match="measured pressure outside"):
        ch.known_values(est, 1e6)
    with pytest.raises(ValueError, match="measured pressure outside"):
        ch.chain_frame(est, ch.model_params(1.37e6), jnp.zeros(2 * 3), -5e6, 0.02)


def test_mesh_checks_catch_nan_nodes_and_displaced_mid_edge_nodes(strip):
    mesh = strip.static.mesh
    assert mesh.element == "TET10"
    check_mesh(mesh)
    nodes = mesh.nodes.copy()
    nodes[5, 1] = np.nan
    with pytest.raises(MeshError, match=r"NaN or infinite coordinates, first is node 5"):
        check_mesh(dataclasses.replace(mesh, nodes=nodes))
    nodes = mesh.nodes.copy()
    mid = int(mesh.cells[0, 4])
    nodes[mid] += 0.6 * np.linalg.norm(mesh.nodes[mesh.cells[0, 1]] - mesh.nodes[mesh.cells[0, 0]]) * np.array([0, 0, 1.0])
    with pytest.raises(MeshError, match=rf"mid-edge node {mid} .* from its edge's midpoint"):
        check_mesh(dataclasses.replace(mesh, nodes=nodes))


@pytest.mark.parametrize("effect,param,value", [
    ("sensor_hysteresis", "width", -0.04), ("clamp_compliance", "k_finger", -15.0),
    ("wall_thickness", "scale", -1.08), ("sensor_coupling", "c", -0.1), ("marker_offsets", "sigma_m", -3e-4),
    ("viscoelastic", "prony", [[-0.15, 1.0]]), ("viscoelastic", "prony", [[0.15, 0.0]]),
    ("sensor_hysteresis", "width", "wide"), ("gravity", "tilt_deg", True), ("gravity", "tilt_deg", float("nan")),
])
def test_lab_configs_refuse_non_physical_magnitudes(tmp_path, effect, param, value):
    with pytest.raises(lc.ConfigError, match=rf"effects\.{effect}\.{param}"):
        lc.make_config("finger", (effect,), overrides={effect: {param: value}})
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"rig": "finger", "effects": {effect: {param: value}}}))
    with pytest.raises(lc.ConfigError, match=rf"c\.json: effects\.{effect}\.{param}"):
        lc.load_config(f)


def test_lab_config_fields_are_typed(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"rig": "finger", "seed": "7"}))
    with pytest.raises(lc.ConfigError, match="seed must be an integer"):
        lc.load_config(f)
    f.write_text(json.dumps({"rig": "finger", "sessions": {"val": "10"}}))
    with pytest.raises(lc.ConfigError, match="sessions.val must be a finite number"):
        lc.load_config(f)
    for effect in lc.APPLIES["finger"]:  # every realistic magnitude is inside its range
        lc.make_config("finger", (effect,))
