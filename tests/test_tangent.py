"""The assembled tangent is the Jacobian of the residual, for every material law, with the
chamber pressure and the constraint layer on (the Newton direction and every implicit
gradient's linear solve rely on it)."""
import jax
import numpy as np
import pytest

import fem_jax as fj
from fem_jax import devices as dv
from fem_jax import linsolve

CELL = (0.03, 0.012, 0.012)  # the finger, coarse: test cost


@pytest.fixture(scope="module")
def loaded_state():
    """A Neo-Hookean equilibrium under pressure and a pad force: away from rest, so geometric
    and follower-pressure terms matter."""
    model = dv.device_model(dv.load("finger"), "neo_hookean", max_cell=CELL)
    params = fj.make_params(model, E=1.4e6, nu=0.45, pressure=2e4, forces=[0.0, 2.0, 0.0, 0.0], density=1100.0)
    res = fj.equilibrium(model, params)
    assert bool(res.converged)
    return params, res.u


@pytest.mark.parametrize("material,stiffening", [("neo_hookean", None), ("corotational", None), ("linear", None),
                                                 ("neo_hookean", 3.0)])
def test_tangent_is_jacobian_of_residual(material, stiffening, loaded_state):
    params, u = loaded_state
    params = params._replace(stiffening=None if stiffening is None else np.asarray(stiffening))
    model = dv.device_model(dv.load("finger"), material, max_cell=CELL)
    K = linsolve.csc_matrix(model.static, np.asarray(fj.tangent_values(model, u, params))).toarray()
    J = np.asarray(jax.jacfwd(lambda w: fj.residual(model, w, params))(u))
    assert np.abs(K - J).max() <= 1e-9 * np.abs(J).max()
    assert np.abs(K - K.T).max() <= 1e-9 * np.abs(K).max()
