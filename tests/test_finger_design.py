"""The bellows finger's design measurements (experiments/finger_design.py): the gap measure and
the observed order of convergence."""
import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from experiments import finger_design as fd
from fem_jax import devices as dv
from fem_jax import parametric as pm


@pytest.fixture(scope="module")
def bellows(tmp_path_factory):
    g = pm.BellowsFingerGeometry()
    dev = dv.load(pm.write_finger_device(g, tmp_path_factory.mktemp("bellows"), "bellows", max_cell=pm.BELLOWS_MAX_CELL))
    return g, dev, fj.build_model(dv.device_mesh(dev), "linear", constraint_EA=g.layer_EA)


def test_gaps_are_the_design_gap_at_rest_and_follow_a_rigid_motion(bellows):
    g, dev, model = bellows
    X = jnp.asarray(model.static.mesh.nodes)
    assert np.allclose(fd.bellows_gaps(model, jnp.zeros_like(X), g), g.gap, rtol=1e-9)
    a = 0.7  # a rigid rotation about y and a translation leave every gap as it was
    R = jnp.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    U = X @ R.T + jnp.array([0.01, -0.02, 0.03]) - X
    assert np.allclose(fd.bellows_gaps(model, U, g), g.gap, rtol=1e-9)


def test_gaps_close_when_the_walls_above_the_spine_are_pushed_together(bellows):
    g, dev, model = bellows
    X = np.asarray(model.static.mesh.nodes)
    lo, hi = g.gaps()[0]
    U = np.zeros_like(X)
    top = X[:, 2] > g.spine
    U[top & (np.abs(X[:, 0] - lo) < 1e-7), 0] = 0.6 * g.gap  # the first gap's near wall moves across it
    gaps = fd.bellows_gaps(model, jnp.asarray(U), g)
    assert np.isclose(gaps[0], 0.4 * g.gap, rtol=1e-6) and np.allclose(gaps[1:], g.gap)
    U[top & (np.abs(X[:, 0] - lo) < 1e-7), 0] = 1.5 * g.gap
    assert fd.bellows_gaps(model, jnp.asarray(U), g)[0] < 0  # interpenetration shows as a negative gap


def test_observed_order_recovers_a_known_order():
    h = np.array([1.0, 0.6, 0.25])
    for p in (0.9, 2.0, 3.1):
        assert np.isclose(fd.observed_order(h, 2.0 + 0.3 * h ** p), p, atol=1e-6)
    assert fd.observed_order(h, [1.0, 1.2, 1.0]) is None  # oscillating: no asymptotic range


def test_lowest_eigenvalue_is_the_tangents(small_finger, small_finger_dev):
    """Shift-invert Lanczos finds the smallest eigenvalue of the assembled tangent (dense check)."""
    from fem_jax.linsolve import csc_matrix

    params, res, _ = fd.solve(small_finger, small_finger_dev, 5e3, small_finger.static.pad_names[0], 0.5)
    assert bool(res.converged)
    K = csc_matrix(small_finger.static, np.asarray(fj.tangent_values(small_finger, res.u, params))).toarray()
    assert np.isclose(fd.lowest_eigenvalue(small_finger, res.u, params), np.linalg.eigvalsh(K)[0], rtol=1e-8)


def test_order_from_two_nested_families():
    """Two families refined 2x, q = q* + C h^p with their own C and h: the order and q* come back."""
    q_star, p = 20.0, 1.3
    fam = lambda C, h: (q_star - C * h ** p, q_star - C * (h / 2) ** p)
    got_p, got_q = fd.order_from_families(fam(3.0, 1.0), fam(2.0, 0.7))
    assert np.isclose(got_p, p, atol=1e-6) and np.isclose(got_q, q_star, atol=1e-6)
    assert fd.order_from_families((1.0, 2.0), (1.0, 2.0)) is None  # identical families fix no order
