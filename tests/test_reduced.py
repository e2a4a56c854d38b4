"""The reduced-order model: exact projection of the full model's energy terms, its tangent
against central differences, ECSW's fit, equilibria and estimates at actuation it was not
trained on against the full model."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from fem_jax import devices as dv
from fem_jax import inverse as inv
from fem_jax import linsolve
from fem_jax import reduced as rd


@pytest.fixture(scope="module")
def finger_rom(small_finger, small_finger_dev):
    p = fj.make_params(small_finger, E=1.37e6, nu=0.45, density=1100.0)
    spec = dv.device_spec(small_finger, small_finger_dev, p, pads="x20mm", qp="jax")
    rm = rd.build_reduced(small_finger, spec, p, n_samples=12, pod_tol=1e-5, ecsw_tol=1e-4, progress=False)
    return small_finger, p, spec, rm


def _all_points(model, rm):
    """The same basis with every quadrature point at weight 1: no hyper-reduction."""
    n = model.cells.shape[0] * model.qweights.shape[1]
    return rd.assemble_reduced(model, np.asarray(rm.V), np.arange(n), np.ones(n), rm.static)


@pytest.mark.parametrize("stiffening", [None, 2.0])
def test_unreduced_projection_equals_full_model(finger_rom, stiffening):
    model, p, _, rm = finger_rom
    full_rm = _all_points(model, rm)
    q = jnp.asarray(np.random.default_rng(0).normal(size=rm.V.shape[1])) * 2e-3
    pp = p._replace(pressure=jnp.asarray(9e3), forces=jnp.array([2.0]), gravity=jnp.array([0.0, 0.0, -9.81]),
                    stiffening=None if stiffening is None else jnp.asarray(stiffening))
    u = rm.V @ q
    r_full = rm.V.T @ fj.residual(model, u, pp)
    assert float(jnp.linalg.norm(rd.reduced_residual(full_rm, q, pp) - r_full)) < 1e-10 * float(jnp.linalg.norm(r_full))
    K = linsolve.csc_matrix(model.static, np.asarray(fj.tangent_values(model, u, pp)))
    K_full = np.asarray(rm.V).T @ (K @ np.asarray(rm.V))
    K_red = np.asarray(rd.reduced_tangent(full_rm, q, pp))
    assert np.abs(K_red - K_full).max() < 1e-10 * np.abs(K_full).max()
    # energies differ by a constant only (the full model's chamber term is relative to v0)
    e = lambda q: float(rd.reduced_energy(full_rm, q, pp) - fj.energy(model, rm.V @ q, pp))
    assert abs(e(q) - e(0.5 * q)) < 1e-10 * abs(float(fj.energy(model, u, pp)))


@pytest.mark.parametrize("stiffening", [None, 2.0])
def test_reduced_tangent_matches_central_differences(finger_rom, stiffening):
    _, p, _, rm = finger_rom
    pp = p._replace(pressure=jnp.asarray(9e3), forces=jnp.array([2.0]),
                    stiffening=None if stiffening is None else jnp.asarray(stiffening))
    q = jnp.asarray(np.random.default_rng(1).normal(size=rm.V.shape[1])) * 2e-3
    v = jnp.asarray(np.random.default_rng(2).normal(size=q.shape[0]))
    h = 1e-6 * float(jnp.linalg.norm(q)) / float(jnp.linalg.norm(v))
    fd = (rd.reduced_residual(rm, q + h * v, pp) - rd.reduced_residual(rm, q - h * v, pp)) / (2 * h)
    Kv = rd.reduced_tangent(rm, q, pp) @ v
    assert float(jnp.linalg.norm(fd - Kv)) < 1e-6 * float(jnp.linalg.norm(Kv))
    # and the residual is the energy's gradient
    g = jax.grad(rd.reduced_energy, argnums=1)(rm, q, pp)
    assert float(jnp.linalg.norm(g - rd.reduced_residual(rm, q, pp))) < 1e-10 * float(jnp.linalg.norm(g))


def test_ecsw_meets_its_tolerance_with_fewer_pieces():
    rng = np.random.default_rng(4)
    # low-rank "force" columns: a handful of pieces reproduce their sum
    G = np.abs(rng.normal(size=(40, 5))) @ np.abs(rng.normal(size=(5, 200)))
    sel, xi, err = rd.ecsw_select(G, 1e-6)
    assert err <= 1e-6 and np.all(xi > 0) and len(sel) < 200
    assert np.linalg.norm(G[:, sel] @ xi - G.sum(1)) <= 1e-6 * np.linalg.norm(G.sum(1))


def test_reduced_equilibrium_matches_full_model_off_training(finger_rom):
    model, p, spec, rm = finger_rom
    assert rm.static.n_points < model.cells.shape[0] * model.qweights.shape[1]  # hyper-reduced
    for lam in rd.sample_actuation(spec, 3, seed=11):  # not the training samples (seed 0)
        pp = inv.with_actuation(model, spec, p, jnp.asarray(lam))
        full = fj.equilibrium(model, pp)
        red = rd.reduced_equilibrium(rm, pp)
        assert bool(full.converged) and bool(red.converged)
        U_full = fj.full_displacement(model, full.u)
        U_red = fj.full_displacement(model, rm.V @ red.u)
        tip = lambda U: np.asarray(fj.effector_positions(model, U, "markers"))[-1]
        disp = np.linalg.norm(tip(U_full) - tip(jnp.zeros_like(U_full)))
        assert np.linalg.norm(tip(U_red) - tip(U_full)) < 1e-2 * disp


def test_reduced_estimate_round_trip(finger_rom):
    model, p, spec, rm = finger_rom
    truth = p._replace(pressure=jnp.asarray(12e3), forces=jnp.array([3.0]))
    res, U = fj.solve_full(model, truth)
    assert bool(res.converged)
    est = inv.estimate(rm, spec, p, inv.readout(model, spec, U), [12e3])
    assert int(est.status) == inv.CONVERGED
    assert float(est.lam[0]) == 12e3
    assert abs(float(est.lam[1]) - 3.0) < 1e-2 * 3.0  # the reduced model's own error, not the solver's
    length = float(np.ptp(np.asarray(model.nodes)[:, 0]))
    err = np.linalg.norm(np.asarray(est.markers - fj.effector_positions(model, U, "markers")), axis=1)
    assert err.max() < 1e-3 * length
    assert est.u.shape == (model.static.n_free,)
    # warm start from the previous frame, and bad input keeps its clear errors
    again = inv.estimate(rm, spec, p, inv.readout(model, spec, U), [12e3], previous=est)
    assert int(again.status) == inv.CONVERGED and int(again.iterations) <= int(est.iterations)
    with pytest.raises(ValueError, match="targets must have shape"):
        inv.estimate(rm, spec, p, np.zeros(3), [12e3])


def test_training_samples_of_the_wrong_shape_are_refused(finger_rom):
    model, p, spec, _ = finger_rom
    with pytest.raises(ValueError, match=r"samples must have shape \(k, 2\)"):
        rd.build_reduced(model, spec, p, samples=np.zeros((4, 3)), progress=False)


def test_a_saved_reduced_model_loads_only_under_its_own_fingerprint(finger_rom, tmp_path):
    model, p, spec, rm = finger_rom
    opts = dict(n_samples=12, pod_tol=1e-5, ecsw_tol=1e-4)
    fp = rd.fingerprint(model, spec, p, opts)
    path = rd.save_reduced(tmp_path / "rm.npz", rm, fp)
    back = rd.load_reduced(path, model, fp)
    for a, b in zip(jax.tree_util.tree_leaves(rm), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert back.static.n_modes == rm.static.n_modes and back.full is model
    # anything it was trained from, changed, is another fingerprint: never loaded
    stale = [rd.fingerprint(model, spec, p._replace(E=p.E * 1.01), opts),
             rd.fingerprint(model, spec, p, dict(opts, n_samples=13)),
             rd.fingerprint(model, dataclasses.replace(spec, upper=tuple(2 * u for u in spec.upper)), p, opts),
             rd.fingerprint(dataclasses.replace(model, nodes=model.nodes * 1.001), spec, p, opts)]
    assert len(set(stale + [fp])) == 5
    assert all(rd.load_reduced(path, model, f) is None for f in stale)
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(path.read_bytes()[:-100])
    assert rd.load_reduced(truncated, model, fp) is None and rd.load_reduced(tmp_path / "none.npz", model, fp) is None
    # the cache trains once, then reads
    calls = []
    train = lambda: calls.append(1) or rm
    first = rd.cached_reduced(tmp_path / "cache", "t", model, spec, p, opts, train)
    again = rd.cached_reduced(tmp_path / "cache", "t", model, spec, p, opts, train)
    assert len(calls) == 1 and first is rm and np.array_equal(np.asarray(again.V), np.asarray(rm.V))
    # a shipped model under the same fingerprint is read and nothing is written beside it; one
    # whose file name is current but whose content was trained from something else is not used
    shipped, cache = tmp_path / "shipped", tmp_path / "cache2"
    rd.save_reduced(shipped / rd.reduced_file("s", fp), rm, fp)
    got = rd.cached_reduced(cache, "s", model, spec, p, opts, train, shipped=shipped)
    assert len(calls) == 1 and not cache.exists() and np.array_equal(np.asarray(got.V), np.asarray(rm.V))
    rd.save_reduced(shipped / rd.reduced_file("s", fp), rm, stale[0])
    rd.cached_reduced(cache, "s", model, spec, p, opts, train, shipped=shipped)
    assert len(calls) == 2 and (cache / rd.reduced_file("s", fp)).exists()


def test_the_shipped_reduced_chains_are_current(tmp_path, monkeypatch):
    """meshes/reduced/ holds, for each device shipped there, its chain's every problem under the
    fingerprint of today's mesh, law, problem and training (so the main job reads it instead of
    training for minutes); a stale file would be retrained by every run -- rerun
    `python -m experiments.ship_reduced` after changing any of those. Shipping again keeps them
    and removes only the device's stale files."""
    from calibration import chain as ch
    from experiments import ship_reduced as sr

    for device in sr.SHIPPED:
        est = ch.make_estimator(device)
        files = sr.shipped_files(device, est)
        assert len(files) >= 1
        for name, fp in files.items():
            path = rd.SHIPPED_REDUCED_DIR / name
            assert path.exists(), f"{path} missing: rerun python -m experiments.ship_reduced"
            with np.load(path, allow_pickle=False) as z:
                assert json.loads(z["meta"].tobytes().decode())["fingerprint"] == fp
    # shipping again into a folder holding them, a stale one of the same problem and another
    # device's file: nothing retrained, the stale one removed, the other device's kept
    folder = tmp_path / "reduced"
    folder.mkdir()
    for name in files:
        (folder / name).symlink_to(rd.SHIPPED_REDUCED_DIR / name)
    stale = folder / rd.reduced_file(next(iter(files)).rsplit("_", 1)[0], "0" * 64)
    other = folder / rd.reduced_file("chain_other_device_x20mm", "1" * 64)
    stale.write_bytes(b"stale")
    other.write_bytes(b"other")
    monkeypatch.setattr(rd, "SHIPPED_REDUCED_DIR", folder)
    monkeypatch.setattr(rd, "build_reduced", lambda *a, **k: pytest.fail("a shipped problem was retrained"))
    assert sr.ship(device, est) == sorted(files)
    assert not stale.exists() and other.exists() and all((folder / n).exists() for n in files)


def test_common_shape_is_exact_and_compiles_once(finger_rom):
    """Models padded to one shape (more modes, more quadrature points) have the same equilibria
    as before, their padding modes stay at zero, and one compilation serves them all."""
    model, p, spec, rm = finger_rom
    V = np.asarray(rm.V)
    n = model.cells.shape[0] * model.qweights.shape[1]
    big = rd.assemble_reduced(model, V, np.arange(n), np.ones(n), rm.static)
    small = rd.assemble_reduced(model, V[:, :-2], np.arange(0, n, 2), 2 * np.ones(len(range(0, n, 2))), rm.static)
    pb, ps = rd.common_shape([big, small], p)
    assert pb.static is ps.static and ps.V.shape == big.V.shape and ps.gp_w.shape == big.gp_w.shape
    assert np.all(np.asarray(ps.inert)[-2:] > 0) and np.all(np.asarray(ps.inert)[:-2] == 0)
    pp = inv.with_actuation(model, spec, p, jnp.asarray(rd.sample_actuation(spec, 1, seed=5)[0]))
    eq = jax.jit(lambda m, q: rd.reduced_newton(m, pp, q))
    before = eq._cache_size()
    for padded, plain in ((pb, big), (ps, small)):
        a = eq(padded, jnp.zeros(padded.V.shape[1]))
        b = rd.reduced_equilibrium(plain, pp)
        assert bool(a.converged) and bool(b.converged)
        np.testing.assert_allclose(np.asarray(padded.V @ a.u), np.asarray(plain.V @ b.u), rtol=0, atol=1e-12)
        assert np.all(np.asarray(a.u)[plain.V.shape[1]:] == 0)
    assert eq._cache_size() - before == 1
    # models that cannot share one shape (another mesh, other predictors) are left as they are
    with_pred = dataclasses.replace(small, snap_q=jnp.zeros((3, small.V.shape[1])))
    out = rd.common_shape([big, with_pred], p)
    assert out[0] is big and out[1] is with_pred
