"""The inverse problem: round trips, QP backends, equalities and bounds, bad input, implicit
derivatives of the estimator (central differences, float64)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax import inverse as inv


@pytest.fixture(scope="module")
def finger_case(small_finger, small_finger_dev):
    p = fj.make_params(small_finger, E=1.37e6, nu=0.45, density=1100.0)
    spec = dv.device_spec(small_finger, small_finger_dev, p, pads="x20mm")
    return small_finger, p, spec


def _forward(model, params):
    res, U = fj.solve_full(model, params)
    assert bool(res.converged)
    return U


@pytest.mark.parametrize("qp", ["clarabel", "jax"])
def test_finger_round_trip_recovers_force_and_markers(finger_case, qp):
    model, p, spec = finger_case
    spec = dataclasses.replace(spec, qp=qp)
    truth = p._replace(pressure=jnp.asarray(12e3), forces=jnp.array([3.0]))
    U = _forward(model, truth)
    est = inv.estimate(model, spec, p, inv.readout(model, spec, U), [12e3])
    assert int(est.status) == inv.CONVERGED
    assert float(est.lam[0]) == 12e3  # the pressure equality holds exactly
    assert abs(float(est.lam[1]) - 3.0) < 1e-3 * 3.0
    length = float(np.ptp(np.asarray(model.nodes)[:, 0]))
    err = np.linalg.norm(np.asarray(est.markers - fj.effector_positions(model, U, "markers")), axis=1)
    assert err.max() < 1e-3 * length


def test_force_bound_is_never_violated(finger_case):
    model, p, spec = finger_case
    # a shape that needs more force than allowed: the force stops at its bound, and the
    # residual it leaves is far above the readout noise -- a poor fit, not an estimate
    U = _forward(model, p._replace(pressure=jnp.asarray(5e3), forces=jnp.array([2.0 * pm.FINGER_MAX_FORCE])))
    for qp in ("clarabel", "jax"):
        s = dataclasses.replace(spec, qp=qp)
        est = inv.estimate(model, s, p, inv.readout(model, s, U), [5e3])
        assert int(est.status) == inv.Status.POOR_FIT
        assert float(est.lam[1]) <= pm.FINGER_MAX_FORCE + 1e-9
        assert np.isclose(float(est.lam[1]), pm.FINGER_MAX_FORCE, rtol=1e-6)
        assert float(est.lam[0]) == 5e3


def test_jax_qp_matches_clarabel_on_random_instances():
    rng = np.random.default_rng(3)
    active = 0
    for trial in range(40):
        n = int(rng.integers(1, 7))
        A = rng.standard_normal((n + 3, n))
        P = A.T @ A + 1e-3 * np.eye(n)
        q = 3 * rng.standard_normal(n)
        lb, ub = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
        if n > 1 and trial % 3 == 0:
            lb[0] = ub[0] = 0.3  # a known component (equality)
        x_jax, ok_jax = inv.solve_box_qp_jax(jnp.asarray(P), jnp.asarray(q), jnp.asarray(lb), jnp.asarray(ub))
        x_cl, ok_cl = inv.solve_box_qp_clarabel(jnp.asarray(P), jnp.asarray(q), jnp.asarray(lb), jnp.asarray(ub))
        assert bool(ok_jax) and bool(ok_cl)
        assert np.all(np.asarray(x_jax) >= lb - 1e-12) and np.all(np.asarray(x_jax) <= ub + 1e-12)
        assert np.max(np.abs(np.asarray(x_jax) - x_cl)) < 1e-6, (trial, x_jax, x_cl)
        active += int(np.sum(np.isclose(np.asarray(x_jax), lb) | np.isclose(np.asarray(x_jax), ub)))
    assert active > 20  # the instances do exercise active bounds


def test_bad_input_gives_clear_errors(finger_case):
    model, p, spec = finger_case
    m = 2 * len(model.static.mesh.point_sets["sensor"])
    with pytest.raises(ValueError, match="shape"):
        inv.estimate(model, spec, p, np.zeros(m + 1), [1e3])
    with pytest.raises(ValueError, match="NaN"):
        inv.estimate(model, spec, p, np.full(m, np.nan), [1e3])
    with pytest.raises(ValueError, match="outside its allowed range"):
        inv.estimate(model, spec, p, np.zeros(m), [1e9])
    with pytest.raises(ValueError, match="known actuation"):
        inv.estimate(model, spec, p, np.zeros(m), [1e3, 2.0])
    # unchecked, the jitted estimator reports it as a status instead of estimating
    est = inv.estimate(model, spec, p, np.full(m, np.nan), [1e3], check=False)
    assert int(est.status) == inv.BAD_INPUT


def test_differentiable_estimate_matches_central_differences(finger_case):
    model, p, spec = finger_case
    # converge the estimate far below the FD error so the check measures the derivative
    spec = dataclasses.replace(spec, gn_rtol=1e-11, newton=fj.NewtonOptions(rtol=1e-13, stall_rtol=1e-9))
    truth = p._replace(pressure=jnp.asarray(10e3), forces=jnp.array([2.0]))
    U = _forward(model, truth)
    target = inv.readout(model, spec, U) + 1e-5 * jnp.sin(jnp.arange(2 * 3.0))  # not exactly reachable
    known = jnp.array([10e3])

    def outputs(E, scale, tgt):
        lam, Ue, _ = inv.differentiable_estimate(model, spec, p._replace(E=E, scale=scale), tgt, known)
        return lam[1] + 50.0 * fj.effector_positions(model, Ue, "tip")[0, 2]

    E0, s0 = jnp.asarray(1.37e6), jnp.asarray(1.1)
    g = jax.grad(outputs, argnums=(0, 1, 2))(E0, s0, target)
    f = lambda E, s, t: float(outputs(E, s, t))

    def central(shift, h):  # Richardson-extrapolated central difference, O(h^4)
        c = lambda k: (f(*shift(k)) - f(*shift(-k))) / (2 * k)
        return (4 * c(h / 2) - c(h)) / 3

    fd_E = central(lambda k: (E0 + k, s0, target), 1e-3 * 1.37e6)
    fd_s = central(lambda k: (E0, s0 + k, target), 1e-3)
    d = jnp.zeros_like(target).at[1].set(1.0)
    fd_t = central(lambda k: (E0, s0, target + k * d), 1e-5)
    for name, analytic, fd in [("E", float(g[0]), fd_E), ("scale", float(g[1]), fd_s), ("target", float(g[2] @ d), fd_t)]:
        assert abs(analytic - fd) <= 1e-5 * abs(fd), (name, analytic, fd)


def test_strip_round_trip_with_forces_off_the_estimator_pads():
    """Shapes made by forces at 50 and 100 mm (not among the six pads): the estimate reproduces
    the sensed angles, the moment along the sensed part and the resultant force; the tip error
    (beyond the sensor, carried by the mechanics) is reported by bench_estimate, bounded here."""
    from fem_jax.model import Pad
    dev, g = dv.load("strip"), pm.StripGeometry()
    extra = (Pad("t50mm", (0.050, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius),
             Pad("t100mm", (0.100, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius))
    model = fj.build_model(dv.device_mesh(dev, max_cell=(0.010, 0.005, 0.002), min_cell=None), dev.material.law,
                           pads=dev.pads + extra)
    p = dv.device_params(model, dev)
    six = dev.pad_names  # the paper's six
    spec = dv.device_spec(model, dev, p, pads=six)
    f_true = {"t50mm": -0.03, "t100mm": 0.02}  # [N] along each pad's direction (+z here)
    forces = np.zeros(len(model.static.pad_names))
    for name, f in f_true.items():
        forces[model.static.pad_names.index(name)] = f
    U = _forward(model, p._replace(forces=jnp.asarray(forces)))
    target = inv.readout(model, spec, U)
    est = inv.estimate(model, spec, p, target, [])
    assert int(est.status) == inv.CONVERGED
    assert np.all(np.abs(np.asarray(est.lam)) <= 1.0 + 1e-12)
    # sensed angles reproduced to a small fraction of the signal
    assert np.linalg.norm(np.asarray(est.effector_residual)) < 0.02 * np.linalg.norm(np.asarray(target))
    # the bending moment carried by each sensed 10 mm segment (mean over it, dead loads at
    # their reference lever arms) and the resultant force: what the sensed curvature fixes
    x_of = {pd.name: pd.centre[0] for pd in dev.pads + extra}
    dz_of = {name: float(model.pad_dirs[i, 2]) for i, name in enumerate(model.static.pad_names)}
    xs = np.linspace(0.0, g.sensor_length, 801)

    def segment_moments(named_forces):
        M = sum(f * dz_of[n] * np.clip(x_of[n] - xs, 0.0, None) for n, f in named_forces)
        return M[:-1].reshape(8, 100).mean(axis=1)

    M_true = segment_moments(f_true.items())
    M_est = segment_moments(zip(six, np.asarray(est.lam)))
    assert np.max(np.abs(M_est - M_true)) < 0.05 * np.max(np.abs(M_true)), (M_est, M_true)
    F_true = sum(f * dz_of[n] for n, f in f_true.items())
    F_est = sum(float(l) * dz_of[n] for n, l in zip(six, est.lam))
    assert abs(F_est - F_true) < 0.1 * abs(f_true["t50mm"]), (F_est, F_true)
    tip = lambda V: np.asarray(fj.effector_positions(model, V, "tip"))[0]
    assert np.linalg.norm(tip(fj.full_displacement(model, est.u)) - tip(U)) < 0.02 * g.length


def test_sequence_helper_warm_starts_each_frame(finger_case):
    model, p, spec = finger_case
    forces = [1.0, 1.2, 1.4]
    targets = [np.asarray(inv.readout(model, spec, _forward(model, p._replace(pressure=jnp.asarray(8e3),
                                                                            forces=jnp.array([f])))))
               for f in forces]
    out = inv.estimate_sequence(model, spec, p, targets, np.full((3, 1), 8e3), progress=False)
    assert [int(r.status) for r in out] == [inv.CONVERGED] * 3
    assert np.allclose([float(r.lam[1]) for r in out], forces, rtol=1e-3)
    cold = inv.estimate(model, spec, p, targets[2], [8e3])
    assert int(out[2].iterations) <= int(cold.iterations)  # the previous frame is a better start than rest


def test_estimate_is_exact_in_E_and_scale(finger_case):
    # equilibria depend on p / E and f / (s E): with the regulariser following E and s, the
    # estimate at (2 E, 1.5 s) of the same shape is the pressure x 2 and the force x 3 -- with
    # a regulariser strong enough (eps) that a frozen one would visibly break it. The
    # constraint layer's penalty EA is the one term that does not scale with s E by itself
    # (0.1 % in this force here): scaled with it, the model is exact
    model, p, spec = finger_case
    spec = dataclasses.replace(spec, eps=1e-2, gn_rtol=1e-10)
    target = inv.readout(model, spec, _forward(model, p._replace(pressure=jnp.asarray(6e3), forces=jnp.array([2.0]))))
    a = inv.estimate(model, spec, p, target, [6e3])
    stiff = p._replace(E=2 * p.E, scale=jnp.asarray(1.5))
    b = inv.estimate(dataclasses.replace(model, bar_EA=3 * model.bar_EA), spec, stiff, target, [12e3])
    assert int(a.status) == int(b.status) == inv.Status.CONVERGED
    assert abs(float(a.lam[1]) - 2.0) > 1e-3  # the regulariser does move this estimate
    np.testing.assert_allclose(float(b.lam[1]), 3.0 * float(a.lam[1]), rtol=1e-7)
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=1e-6, atol=1e-12)
    S = np.asarray(inv.regulariser_weights(spec, stiff))
    np.testing.assert_allclose(S, np.asarray(spec.S_diag) / np.array([4.0, 9.0]), rtol=1e-12)
