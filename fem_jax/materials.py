"""Hyperelastic strain-energy densities psi(F; E, nu) [J/m^3], written once per material.

Each law is a pure function of the deformation gradient F (3, 3) and the Lame parameters;
forces and tangent stiffnesses come from automatic differentiation of the total energy, so
every law has an exact, symmetric tangent.

- "linear": Hooke's law on the small strain sym(F) - I (SOFA TetrahedronFEMForceField, method
  "small"). Not frame-indifferent: large rotations produce spurious strain.
- "corotational": Hooke's law on the stretch S = R^T F, R the polar rotation of F (SOFA's
  method "large" uses one rotation per element from a QR of its edges; here R is taken per
  quadrature point by polar decomposition, which is smooth at F = I where an SVD is not).
- "neo_hookean": compressible Neo-Hookean, mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2.
All three agree to first order at F = I (same small-strain modulus E, Poisson ratio nu).

Other laws plug in as a `MaterialLaw`: any hashable object with a method
`energy_density(F, E, nu)` (and optionally a closed-form `first_piola(F, E, nu)` and batched
`material_tangent(F, E, nu)`; otherwise P = d psi / dF and C = dP/dF by autodiff). The synthetic lab's Yeoh law is one.

`STIFFENING` is the one higher-order term a model adds to its law when the body stiffens at
large strain (`Params.stiffening`): a Yeoh-type second term of the deviatoric invariant.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

MATERIALS = ("linear", "corotational", "neo_hookean")
# SOFA's TetrahedronFEMForceField method names: "small" is small-strain linear elasticity,
# "large" and "polar" the corotational formulation (large rotations, small strain)
MATERIAL_ALIASES = {"small": "linear", "large": "corotational", "polar": "corotational"}


def check_material(material) -> None:
    """ValueError unless `material` names a built-in law or is a MaterialLaw object."""
    if isinstance(material, str):
        if material not in MATERIALS:
            raise ValueError(f"unknown material {material!r}; choose one of {MATERIALS} or pass a MaterialLaw")
    elif not callable(getattr(material, "energy_density", None)):
        raise ValueError(f"material {material!r} is neither a name in {MATERIALS} nor an object with "
                         "energy_density(F, E, nu)")


class StiffeningTerm:
    """psi_2 = C10 (I1bar - 3)^2 [J/m^3] with C10 = mu / 2 (the Neo-Hookean's first coefficient) and
    I1bar = J^(-2/3) tr(F^T F): weighted by Params.stiffening = C20 / C10 [-] it is the second
    term of a Yeoh law on top of any law here. I1bar - 3 is second order in the strain, so the
    term is fourth order: the small-strain modulus E stays what it was, and it is linear in E
    (the reduced chain stays exact in E)."""

    def energy_density(self, F, E, nu):
        mu, _ = lame(E, nu)
        return 0.5 * mu * (_i1bar(F) - 3.0) ** 2

    def first_piola(self, F, E, nu):
        """P = mu (I1bar - 3) A (3, 3) [Pa], A = dI1bar/dF = J^(-2/3) (2 F - 2/3 I1 F^-T)."""
        mu, _ = lame(E, nu)
        return mu * (_i1bar(F) - 3.0) * _di1bar(F)

    def material_tangent(self, F, E, nu):
        """C = dP/dF (g, 3, 3, 3, 3) [Pa] at a batch F (g, 3, 3), in closed form: autodiff of
        the stress through det and the inverse cost the reduced chain ~25x its base law's
        tangent. C = mu [A (x) A + (I1bar - 3) dA/dF], with H = F^-T, B = 2 F - 2/3 I1 H and
        dA_ij/dF_kl = J^(-2/3) [2 d_ik d_jl - 2/3 B_ij H_kl - 4/3 H_ij F_kl + 2/3 I1 H_il H_kj]."""
        mu, _ = lame(E, nu)
        H = jax.vmap(lambda X: inv3(X).T)(F)
        i1 = jnp.einsum("gij,gij->g", F, F)
        c = det3(F) ** (-2.0 / 3.0)
        B = 2.0 * F - (2.0 / 3.0) * i1[:, None, None] * H
        A = c[:, None, None] * B
        x = lambda v: v[:, None, None, None, None]
        dA = x(c) * (2.0 * jnp.eye(9).reshape(1, 3, 3, 3, 3)
                     - (2.0 / 3.0) * jnp.einsum("gij,gkl->gijkl", B, H)
                     - (4.0 / 3.0) * jnp.einsum("gij,gkl->gijkl", H, F)
                     + (2.0 / 3.0) * x(i1) * jnp.einsum("gil,gkj->gijkl", H, H))
        return mu * (jnp.einsum("gij,gkl->gijkl", A, A) + x(c * i1 - 3.0) * dA)

    def __repr__(self):
        return "STIFFENING"


STIFFENING = StiffeningTerm()


def det3(F):
    """det F of F (..., 3, 3) by cofactors (cheap under nested autodiff, unlike an LU)."""
    return jnp.einsum("...i,...i->...", F[..., 0, :], jnp.cross(F[..., 1, :], F[..., 2, :]))


def _i1bar(F):
    """J^(-2/3) tr(F^T F) [-] of F (3, 3)."""
    return jnp.sum(F * F) * det3(F) ** (-2.0 / 3.0)


def _di1bar(F):
    """dI1bar/dF (3, 3) [-] = J^(-2/3) (2 F - 2/3 I1 F^-T)."""
    return det3(F) ** (-2.0 / 3.0) * (2.0 * F - (2.0 / 3.0) * jnp.sum(F * F) * inv3(F).T)


def lame(E, nu):
    """Lame parameters (mu, lam) [Pa] from Young's modulus E [Pa] and Poisson ratio nu."""
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


def inv3(X):
    """Closed-form 3x3 inverse (adjugate / det): much cheaper under nested autodiff than LU."""
    a, b = X[(1, 2, 0), :], X[(2, 0, 1), :]
    cof = jnp.cross(a, b)  # row i: cofactors of row i, i.e. columns of adj(X)^T
    det = jnp.dot(X[0], cof[0])
    return cof.T / det


def polar_rotation(F, iterations: int = 7):
    """Rotation factor R of F = R S by Higham's scaled Newton iteration X <- (g X + X^-T / g)/2.

    Converges quadratically for any nonsingular F; a fixed, unrolled iteration count keeps it
    jittable and differentiable (the derivative of the converged iteration is that of the
    polar factor). Seven steps reach machine precision for stretches up to about 3.
    """
    X = F
    for _ in range(iterations):
        Xinv_T = inv3(X).T
        # Frobenius-norm scaling speeds the early iterations for large stretches
        g = jnp.sqrt(jnp.sqrt(jnp.sum(Xinv_T * Xinv_T) / jnp.sum(X * X)))
        X = 0.5 * (g * X + Xinv_T / g)
    return X


def _hooke(eps, mu, lam):
    tr = jnp.trace(eps)
    return mu * jnp.sum(eps * eps) + 0.5 * lam * tr * tr


def energy_density(material: str, F, E, nu):
    """Strain energy per reference volume [J/m^3] of F (3, 3) for the named material (or law)."""
    if not isinstance(material, str):
        return material.energy_density(F, E, nu)
    mu, lam = lame(E, nu)
    I = jnp.eye(3)
    if material == "linear":
        H = F - I
        return _hooke(0.5 * (H + H.T), mu, lam)
    if material == "corotational":
        S = polar_rotation(F).T @ F
        return _hooke(0.5 * (S + S.T) - I, mu, lam)
    if material == "neo_hookean":
        J = jnp.linalg.det(F)
        logJ = jnp.log(J)  # NaN for inverted elements: Newton's line search rejects such steps
        return 0.5 * mu * (jnp.sum(F * F) - 3.0) - mu * logJ + 0.5 * lam * logJ * logJ
    raise ValueError(f"unknown material {material!r}; choose one of {MATERIALS}")


def first_piola(material: str, F, E, nu):
    """First Piola-Kirchhoff stress P = d psi / dF (3, 3) [Pa], in closed form.

    Closed forms keep residual and tangent cheap (the corotational one avoids differentiating
    the polar iteration in reverse mode; derivative terms through R vanish because the polar
    factor maximises tr(R^T F)). Tests check each against autodiff of `energy_density`."""
    if not isinstance(material, str):
        closed = getattr(material, "first_piola", None)
        return closed(F, E, nu) if callable(closed) else jax.grad(material.energy_density)(F, E, nu)
    mu, lam = lame(E, nu)
    I = jnp.eye(3)
    if material == "linear":
        H = F - I
        eps = 0.5 * (H + H.T)
        return 2.0 * mu * eps + lam * jnp.trace(eps) * I
    if material == "corotational":
        R = polar_rotation(F)
        trS = jnp.sum(R * F)
        return 2.0 * mu * (F - R) + lam * (trS - 3.0) * R
    if material == "neo_hookean":
        Finv_T = inv3(F).T
        return mu * (F - Finv_T) + lam * jnp.log(jnp.linalg.det(F)) * Finv_T
    raise ValueError(f"unknown material {material!r}; choose one of {MATERIALS}")


def neo_hookean_tangent_terms(F, E, nu):
    """What the closed-form Neo-Hookean tangent is made of, at a batch of F (g, 3, 3):
    H = F^-T (g, 3, 3), the coefficient of its H_il H_kj term mu - lam ln J (g,) [Pa], and
    (mu, lam) [Pa]; `material_tangent` and the element stiffness of `model` contract them."""
    mu, lam = lame(E, nu)
    H = jax.vmap(lambda X: inv3(X).T)(F)
    lnJ = jnp.log(det3(F))
    return H, mu - lam * lnJ, mu, lam


def material_tangent(material, F, E, nu):
    """C = dP/dF (g, 3, 3, 3, 3) [Pa] at a batch of F (g, 3, 3): a law's own closed form where it
    has one (`STIFFENING`'s), closed form for the Neo-Hookean law (C_ijkl = mu d_ik d_jl + (mu - lam ln J) H_il H_kj + lam H_ij H_kl, H = F^-T;
    three times cheaper than autodiff here), forward-mode autodiff of `first_piola` otherwise."""
    closed = getattr(material, "material_tangent", None)
    if callable(closed):
        return closed(F, E, nu)
    if material == "neo_hookean":
        H, a, mu, lam = neo_hookean_tangent_terms(F, E, nu)
        a = a[:, None, None, None, None]
        return (mu * jnp.eye(9).reshape(1, 3, 3, 3, 3) + a * jnp.einsum("gil,gkj->gijkl", H, H)
                + lam * H[:, :, :, None, None] * H[:, None, None, :, :])
    return jax.vmap(jax.jacfwd(first_piola, argnums=1), in_axes=(None, 0, None, None))(material, F, E, nu)


def cauchy_stress(material: str, F, E, nu):
    """Cauchy stress sigma = P F^T / J [Pa]."""
    return first_piola(material, F, E, nu) @ F.T / jnp.linalg.det(F)
