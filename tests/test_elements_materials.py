"""Shape functions and material laws: properties that fail if a formula is wrong."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fem_jax import MATERIALS, energy_density
from fem_jax.element import tet_shape, tri_shape
from fem_jax.materials import STIFFENING, first_piola, material_tangent, polar_rotation

NODE_BARY = np.vstack([np.eye(4), [0.5 * (np.eye(4)[i] + np.eye(4)[j]) for i, j in [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]]])


def test_tet10_kronecker_and_partition_of_unity():
    N, dN = tet_shape(NODE_BARY, 10)
    np.testing.assert_allclose(N, np.eye(10), atol=1e-14)
    L = np.random.default_rng(0).dirichlet(np.ones(4), size=20)
    N, dN = tet_shape(L, 10)
    np.testing.assert_allclose(N.sum(-1), 1.0, atol=1e-13)
    # derivative check against central differences along each barycentric direction
    h = 1e-6
    for k in range(4):
        e = np.zeros(4); e[k] = h
        fd = (tet_shape(L + e, 10)[0] - tet_shape(L - e, 10)[0]) / (2 * h)
        np.testing.assert_allclose(dN[..., k], fd, atol=1e-8)


def test_tri6_integrates_mid_edge_thirds():
    # on a flat quadratic face the corners carry no load and the mid-edge nodes a third each
    from fem_jax.element import TRI_QUAD_POINTS, TRI_QUAD_WEIGHTS
    N, _ = tri_shape(TRI_QUAD_POINTS, 6)
    shares = TRI_QUAD_WEIGHTS @ N
    np.testing.assert_allclose(shares, [0, 0, 0, 1 / 3, 1 / 3, 1 / 3], atol=1e-12)


def _random_F(seed, amp=0.3):
    return np.eye(3) + amp * np.random.default_rng(seed).standard_normal((3, 3))


@pytest.mark.parametrize("material", MATERIALS)
def test_closed_form_stress_is_energy_gradient(material):
    F = jnp.asarray(_random_F(1))
    P = first_piola(material, F, 2e6, 0.45)
    P_ad = jax.grad(energy_density, argnums=1)(material, F, 2e6, 0.45)
    np.testing.assert_allclose(P, P_ad, rtol=1e-9, atol=1e-6)


def test_stiffening_closed_forms_are_the_energy_derivatives():
    """STIFFENING's closed-form stress and tangent (what the reduced chain's Newton steps and
    implicit derivatives use) equal autodiff of its energy at large random strains; the stress
    also equals central differences of the energy (float64)."""
    E, nu = 2e6, 0.45
    F = jnp.asarray(np.stack([_random_F(s, 0.35) for s in range(5)]))
    psi = lambda f: STIFFENING.energy_density(f, E, nu)
    P = jax.vmap(lambda f: first_piola(STIFFENING, f, E, nu))(F)
    np.testing.assert_allclose(P, jax.vmap(jax.grad(psi))(F), rtol=1e-10, atol=1e-9 * float(jnp.abs(P).max()))
    e = np.zeros((3, 3)); e[1, 2] = 1e-6
    fd = (psi(F[0] + e) - psi(F[0] - e)) / 2e-6
    assert float(P[0, 1, 2]) == pytest.approx(float(fd), rel=1e-6)
    C = material_tangent(STIFFENING, F, E, nu)
    C_ad = jax.vmap(jax.jacfwd(jax.grad(psi)))(F)
    np.testing.assert_allclose(C, C_ad, rtol=1e-10, atol=1e-9 * float(jnp.abs(C_ad).max()))
    np.testing.assert_allclose(C, jnp.einsum("gijkl->gklij", C), atol=1e-9 * float(jnp.abs(C).max()))  # symmetric


@pytest.mark.parametrize("material", MATERIALS)
def test_small_strain_limit_is_hooke(material):
    E, nu = 3e6, 0.3
    eps = 1e-7 * np.array([[1.0, 0.3, 0.0], [0.3, -0.5, 0.2], [0.0, 0.2, 0.4]])
    P = np.asarray(first_piola(material, jnp.eye(3) + eps, E, nu))
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    np.testing.assert_allclose(P, 2 * mu * eps + lam * np.trace(eps) * np.eye(3), rtol=1e-5, atol=1e-8)


def test_stiffening_term_is_fourth_order_at_rest_and_grows_with_strain():
    """STIFFENING leaves the small-strain modulus alone (psi_2 ~ strain^4, so E identified from
    small strains is unchanged) and is zero for any rotation, but stiffens a large stretch."""
    E, nu = 1.2e6, 0.45
    H = jnp.asarray(np.random.default_rng(3).standard_normal((3, 3)))
    psi = lambda a: float(STIFFENING.energy_density(jnp.eye(3) + a * H, E, nu))
    assert psi(1e-2) / psi(2e-2) == pytest.approx(1 / 16, rel=0.05)
    R = polar_rotation(jnp.asarray(_random_F(4, 0.8)))
    R = R * jnp.sign(jnp.linalg.det(R))   # a proper rotation
    assert abs(float(STIFFENING.energy_density(R, E, nu))) < 1e-6
    F = jnp.diag(jnp.array([1.3, 1 / np.sqrt(1.3), 1 / np.sqrt(1.3)]))   # 30 % uniaxial stretch
    assert float(STIFFENING.energy_density(F, E, nu)) > 1e-3 * float(energy_density("neo_hookean", F, E, nu))


def test_polar_rotation_is_orthogonal_and_symmetrises():
    F = jnp.asarray(_random_F(2, 0.5))
    R = polar_rotation(F)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    S = R.T @ F
    np.testing.assert_allclose(S, S.T, atol=1e-12)
    assert np.linalg.det(R) > 0


@pytest.mark.parametrize("material", ["corotational", "neo_hookean"])
def test_rotation_gives_zero_stress(material):
    c, s = np.cos(0.9), np.sin(0.9)
    R = jnp.asarray([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(first_piola(material, R, 1e6, 0.45), 0.0, atol=1e-7)


def test_linear_material_is_not_frame_indifferent():
    c, s = np.cos(0.9), np.sin(0.9)
    R = jnp.asarray([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    assert float(jnp.abs(first_piola("linear", R, 1e6, 0.45)).max()) > 1e4
