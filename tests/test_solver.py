"""Equilibrium, implicit gradients (central differences, float64) and analytic references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_bvp

import fem_jax as fj
from fem_jax import parametric as pm

TIGHT = fj.NewtonOptions(rtol=1e-13, stall_rtol=1e-7)


def _check_gradients(model, params, loss_of_u, leaves, rel=1e-5, seed=0):
    def loss(p):
        res, U = fj.solve_full(model, p, options=TIGHT)
        return loss_of_u(U), res.converged

    (value, ok), grads = jax.value_and_grad(loss, has_aux=True)(params)
    assert bool(ok)
    rng = np.random.default_rng(seed)
    for name in leaves:
        x = np.asarray(getattr(params, name), float)
        direction = rng.standard_normal(x.shape) if x.ndim else np.array(1.0)
        # relative step 1e-3 (well above the solver's round-off floor) with one Richardson
        # extrapolation, which removes the O(h^2) truncation error of the central difference
        h = 1e-3 * max(np.abs(x).max(), 1e-3)

        def central(step):
            plus = params._replace(**{name: jnp.asarray(x + step * direction)})
            minus = params._replace(**{name: jnp.asarray(x - step * direction)})
            return float((loss(plus)[0] - loss(minus)[0]) / (2 * step))

        fd = (4 * central(h / 2) - central(h)) / 3
        ad = float(np.sum(np.asarray(getattr(grads, name)) * direction))
        assert abs(ad - fd) <= rel * abs(fd) + 1e-14, (name, ad, fd)


def test_strip_gradients_match_central_differences(strip):
    f = np.zeros(6)
    f[[2, 5]] = [2e-3, 1.5e-3]
    p = fj.make_params(strip, E=30e6, nu=0.45, scale=1.2, forces=f, gravity=(0.0, -9.81, 1.0), density=1200.0)
    w = jnp.linspace(1.0, 2.0, 8)

    def loss(U):
        ang = fj.effector_angles(strip, U, "sensor")
        tip = fj.effector_positions(strip, U, "tip")[0]
        return jnp.dot(w, ang) + 30.0 * tip[2] + 10.0 * tip[1]

    _check_gradients(strip, p, loss, ["E", "nu", "scale", "forces", "gravity", "density"])


def test_finger_gradients_match_central_differences(small_finger):
    p = fj.make_params(small_finger, E=1.37e6, nu=0.45, scale=1.1, pressure=15e3, forces=[0.3],
                       gravity=(0.0, 0.0, -9.81), density=1100.0)

    def loss(U):
        pos = fj.effector_positions(small_finger, U, "markers")
        return jnp.sum(pos[:, 2] * jnp.arange(1, pos.shape[0] + 1)) + pos[-1, 0]

    _check_gradients(small_finger, p, loss, ["E", "nu", "scale", "pressure", "forces", "gravity"])


def test_no_recompilation_when_parameters_change(strip):
    p = fj.make_params(strip, E=30e6, forces=np.r_[np.zeros(5), 1e-3], nu=0.45, density=1100.0)
    fj.equilibrium(strip, p)
    size = fj.solver._equilibrium_jit._cache_size()
    for E, nu, f in [(20e6, 0.4, 2e-3), (45e6, 0.3, -1e-3)]:
        res = fj.equilibrium(strip, p._replace(E=jnp.asarray(E), nu=jnp.asarray(nu), forces=p.forces.at[-1].set(f)))
        assert bool(res.converged)
    assert fj.solver._equilibrium_jit._cache_size() == size


def test_rigid_motion_gives_zero_internal_force(strip):
    X = np.asarray(strip.nodes)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    U = jnp.asarray(X @ R.T - X + np.array([0.01, -0.02, 0.03]))
    for material in ["corotational", "neo_hookean"]:
        m = fj.build_model(strip.static.mesh, material)
        p = fj.make_params(m, E=30e6, nu=0.45, density=1100.0)
        f = fj.internal_forces(m, U, p)
        f_scale = float(jnp.abs(fj.internal_forces(m, 1e-3 * U, p)).max())  # a strained reference
        assert float(jnp.abs(f).max()) < 1e-9 * max(f_scale, 1.0) + 1e-9
    m = fj.build_model(strip.static.mesh, "linear")
    assert float(jnp.abs(fj.internal_forces(m, U, fj.make_params(m, E=30e6, nu=0.45, density=1100.0))).max()) > 1.0


def test_non_convergence_is_reported(strip):
    p = fj.make_params(strip, E=30e6, forces=np.r_[np.zeros(5), 1e3], nu=0.45, density=1100.0)  # absurd load: crushes the strip
    res = fj.equilibrium(strip, p, options=fj.NewtonOptions(max_iters=6))
    assert not bool(res.converged)
    assert float(res.load_factor) < 1.0


def _cantilever(cells, L=0.1, b=0.01, h=0.01, material="linear", nu=0.3):
    mesh = fj.box_mesh((L, b, h), cells, "TET10", "cantilever")
    mesh = fj.with_sets(mesh, node_sets={"clamped": np.flatnonzero(mesh.nodes[:, 0] < 1e-12)},
                        point_sets={"tip": [[L, b / 2, h / 2]]})
    pad = fj.Pad("end", (L, b / 2, h / 2), (1.0, 0.0, 0.0), radius=0.45 * min(b, h), direction=(0.0, 0.0, -1.0))
    return fj.build_model(mesh, material, pads=(pad,))


def test_small_deflection_cantilever_matches_timoshenko_and_converges():
    L, b, h, E, nu, P = 0.1, 0.01, 0.01, 1e6, 0.3, 1e-3
    I, A, G = b * h ** 3 / 12, b * h, E / (2 * (1 + nu))
    kappa = 10 * (1 + nu) / (12 + 11 * nu)
    ref = P * L ** 3 / (3 * E * I) + P * L / (kappa * G * A)
    errors = []
    for cells in [(5, 1, 1), (10, 2, 2)]:
        m = _cantilever(cells)
        res, U = fj.solve_full(m, fj.make_params(m, E=E, nu=nu, forces=[P], density=1100.0))
        w = -float(fj.effector_positions(m, U, "tip")[0, 2] - h / 2)
        errors.append(abs(w - ref) / ref)
    assert errors[-1] < 0.03 and errors[-1] < errors[0], errors


def _elastica_tip(alpha):
    """Tip displacement (dx, dz)/L of an inextensible cantilever under a vertical dead tip
    load with PL^2/EI = alpha: theta'' = -alpha cos(theta), theta(0) = 0, theta'(1) = 0."""
    s = np.linspace(0, 1, 201)
    sol = solve_bvp(lambda s, y: np.vstack([y[1], -alpha * np.cos(y[0])]),
                    lambda ya, yb: np.array([ya[0], yb[1]]), s, np.zeros((2, s.size)), tol=1e-10)
    th = sol.sol(s)[0]
    return 1 - np.trapezoid(np.cos(th), s), np.trapezoid(np.sin(th), s)


@pytest.mark.parametrize("material", ["corotational", "neo_hookean"])
def test_large_deflection_cantilever_matches_elastica(material):
    L, b, h, E = 0.1, 0.005, 0.005, 1e6
    m = _cantilever((20, 1, 1), L, b, h, material, nu=0.0)
    I = b * h ** 3 / 12
    for alpha in (1.0, 3.0):
        P = alpha * E * I / L ** 2
        res, U = fj.solve_full(m, fj.make_params(m, E=E, nu=0.0, forces=[P], density=1100.0))
        assert bool(res.converged)
        tip = fj.effector_positions(m, U, "tip")[0] - jnp.array([L, b / 2, h / 2])
        dx, dz = _elastica_tip(alpha)
        assert abs(-float(tip[2]) / L - dz) < 0.03 * dz, (alpha, -float(tip[2]) / L, dz)
        assert abs(-float(tip[0]) / L - dx) < 0.03 * dz, (alpha, -float(tip[0]) / L, dx)


def test_constraint_layer_keeps_its_length(small_finger):
    # the nominal load: DESIGN.md's 1.8 kPa (x the pressure scale) plus 5 N
    p = fj.make_params(small_finger, E=1.37e6, pressure=pm.FINGER_NOMINAL_PRESSURE, forces=[5.0], nu=0.45, density=1100.0)
    res, U = fj.solve_full(small_finger, p)
    assert bool(res.converged)
    assert float(fj.constraint_length_error(small_finger, U)) < 1e-3
    res, U = fj.solve_full(small_finger, p._replace(forces=jnp.zeros(1)))
    assert bool(res.converged)
    assert float(fj.constraint_length_error(small_finger, U)) < 1e-3
    # the roof above the chambers does stretch: the layer is what holds the length
    X = np.asarray(small_finger.nodes)
    top = np.flatnonzero(np.isclose(X[:, 2], X[:, 2].max()))
    x = X[top, 0] + np.asarray(U[top, 0])
    roof_strain = (x.max() - x.min()) / (X[top, 0].max() - X[top, 0].min()) - 1
    assert roof_strain > 10 * abs(float(fj.total_length_error(small_finger, U)))


def _sphere_octant_shell(a, b, n_r, n_s):
    """TET10 mesh of the octant x, y, z >= 0 of a hollow sphere (radii a < b [m]): three
    cubed-sphere patches (the cube faces x = 1, y = 1, z = 1 projected radially), each a
    structured box in (r, s, t) Kuhn-split so shared faces carry the same diagonals; symmetry
    sets on the three coordinate planes, the inner surface as the chamber."""
    from fem_jax.mesh import MeshError, _swap_corners_12, boundary_faces, face_centroids_normals, Mesh
    box = fj.box_mesh((1.0, 1.0, 1.0), (n_r, n_s, n_s), "TET10")
    r = a + (b - a) * box.nodes[:, 0]
    s, t, one = box.nodes[:, 1], box.nodes[:, 2], np.ones(len(box.nodes))
    nodes, cells = [], []
    for k, cube in enumerate([(one, s, t), (s, one, t), (s, t, one)]):
        c = np.stack(cube, 1)
        nodes.append(r[:, None] * c / np.linalg.norm(c, axis=1, keepdims=True))
        cells.append(box.cells + k * len(box.nodes))
    nodes, cells = np.concatenate(nodes), np.concatenate(cells)
    uniq, inv = np.unique(np.round(nodes / b, 10), axis=0, return_inverse=True)
    merged = np.zeros((len(uniq), 3))
    merged[inv.ravel()] = nodes
    cells = inv.ravel()[cells]
    x = merged[cells[:, :4]]
    vol = np.einsum("ki,ki->k", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0])
    cells[vol < 0] = _swap_corners_12(cells[vol < 0], "TET10")
    mesh = Mesh(merged, cells, "TET10", name="sphere_octant")
    faces = boundary_faces(mesh)
    inner = np.all(np.abs(np.linalg.norm(merged[faces], axis=2) - a) < 1e-9 * b, axis=1)
    sets = {name: np.flatnonzero(np.abs(merged[:, ax]) < 1e-12) for ax, name in enumerate(("fixed_x", "fixed_y", "fixed_z"))}
    return fj.with_sets(mesh, node_sets=sets, face_sets={"chamber": faces[inner][:, [0, 2, 1, 5, 4, 3]]})


@pytest.mark.parametrize("material", ["linear", "neo_hookean"])
def test_pressurised_thick_sphere_matches_lame(material):
    """Lame's thick-walled sphere, u(r) = p a^3 / (E (b^3 - a^3)) ((1 - 2 nu) r + (1 + nu) b^3 / (2 r^2)),
    at p / E = 1e-4 (small strain): within 3 % at both surfaces, the error falling under refinement."""
    a, b, E, nu, p = 0.01, 0.02, 1e6, 0.3, 100.0
    lame = lambda r: p * a ** 3 / (E * (b ** 3 - a ** 3)) * ((1 - 2 * nu) * r + (1 + nu) * b ** 3 / (2 * r ** 2))
    errors = []
    for n_r, n_s in [(1, 2), (2, 4)]:
        model = fj.build_model(_sphere_octant_shell(a, b, n_r, n_s), material)
        assert np.isclose(float(model.chamber_v0), np.pi * a ** 3 / 6, rtol=1e-3)  # octant of the cavity
        res, U = fj.solve_full(model, fj.make_params(model, E=E, nu=nu, pressure=p, density=1100.0))
        assert bool(res.converged)
        X = np.asarray(model.nodes)
        R = np.linalg.norm(X, axis=1)
        ur = np.einsum("ki,ki->k", np.asarray(U), X / R[:, None])
        err = max(np.max(np.abs(ur[np.isclose(R, rr)] / lame(rr) - 1)) for rr in (a, b))
        errors.append(err)
    assert errors[-1] < 0.03 and errors[-1] < errors[0], errors
