"""The batched reduced estimator: the same estimates as the sequential one frame by frame,
per-frame status (bad input, poor fit, not converged) never averaged in, implicit gradients
against central differences (float64) and against the full model's."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from fem_jax import batch as bt
from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax import inverse as inv
from fem_jax import reduced as rd

from conftest import tight


@pytest.fixture(scope="module")
def finger_case(small_finger, small_finger_dev):
    p = fj.make_params(small_finger, E=1.37e6, nu=0.45, density=1100.0)
    spec = dv.device_spec(small_finger, small_finger_dev, p, pads="x20mm", qp="jax")
    rm = rd.build_reduced(small_finger, spec, p, n_samples=12, pod_tol=1e-5, ecsw_tol=1e-4, n_predictors=64,
                          progress=False)
    lams = rd.sample_actuation(spec, 5, seed=11)  # not the training samples (seed 0) nor the predictors (1)
    lams[:, 1] = np.clip(lams[:, 1], 0.5, 7.0)  # off the force bounds: differentiable there
    U = [fj.solve_full(small_finger, inv.with_actuation(small_finger, spec, p, jnp.asarray(l)))[1] for l in lams]
    targets = np.array([np.asarray(inv.readout(small_finger, spec, u)) for u in U])
    return small_finger, p, spec, rm, lams, targets, U


def test_batch_equals_sequential_reduced_estimates(finger_case):
    model, p, spec, rm, lams, targets, _ = finger_case
    out = bt.estimate_batch(rm, spec, p, targets, lams[:, :1], chunk=2)  # 3 chunks, the last padded
    assert out.lam.shape == (5, 2) and out.u.shape == (5, model.static.n_free) and out.markers.shape[0] == 5
    assert np.all(np.asarray(out.status) == inv.CONVERGED)
    assert np.all(np.asarray(out.lam[:, 0]) == lams[:, 0])  # the pressure equality exactly
    for k in range(5):
        seq = inv.estimate(rm, spec, p, targets[k], lams[k, :1])
        assert int(seq.status) == inv.CONVERGED
        # both stop at the estimator's tolerance (gn_rtol), from different starts
        assert abs(float(out.lam[k, 1] - seq.lam[1])) < 1e-4 * abs(float(seq.lam[1]))
        assert float(jnp.abs(out.markers[k] - seq.markers).max()) < 1e-8
    # and the estimate is the reduced model's: within its own error of the truth
    assert np.all(np.abs(np.asarray(out.lam[:, 1]) - lams[:, 1]) < 2e-2 * lams[:, 1])


def test_batch_flags_frames_it_cannot_estimate(finger_case):
    model, p, spec, rm, lams, targets, _ = finger_case
    too_hard = fj.solve_full(model, p._replace(pressure=jnp.asarray(5e3), forces=jnp.array([2.0 * pm.FINGER_MAX_FORCE])))[1]
    T = np.stack([targets[0], targets[1], np.asarray(inv.readout(model, spec, too_hard)), targets[2]])
    T[1, 0] = np.nan
    K = np.array([[lams[0, 0]], [lams[1, 0]], [5e3], [pm.FINGER_MAX_PRESSURE * 2]])
    out = bt.estimate_batch(rm, spec, p, T, K, chunk=4)
    assert [inv.Status(int(s)) for s in out.status] == [inv.Status.CONVERGED, inv.Status.BAD_INPUT,
                                                        inv.Status.POOR_FIT, inv.Status.BAD_INPUT]
    assert float(out.lam[2, 1]) <= pm.FINGER_MAX_FORCE + 1e-9
    # an iteration budget too small to converge: flagged, and no number comes out of it
    short = bt.estimate_batch(rm, dataclasses.replace(spec, max_gn_iters=1), p, targets[:2], lams[:2, :1])
    assert set(np.asarray(short.status).tolist()) <= {inv.MAX_ITERATIONS, inv.EQUILIBRIUM_FAILED}
    lam, markers = bt.implicit_batch(rm, spec, p, jnp.asarray(targets[:2]), jnp.asarray(lams[:2, :1]), short)
    assert np.all(np.isnan(np.asarray(lam))) and np.all(np.isnan(np.asarray(markers)))


def test_batch_refuses_wrong_shapes(finger_case):
    _, p, spec, rm, lams, targets, _ = finger_case
    with pytest.raises(ValueError, match=r"targets must have shape \(T, 6\)"):
        bt.estimate_batch(rm, spec, p, targets[:, :3], lams[:, :1])
    with pytest.raises(ValueError, match=r"known actuation must have shape \(5, 1\)"):
        bt.estimate_batch(rm, spec, p, targets, lams)
    bare = rd.assemble_reduced(rm.full, np.asarray(rm.V), np.arange(3), np.ones(3), rm.static)
    with pytest.raises(ValueError, match="keeps no predictors"):
        bt.estimate_batch(bare, spec, p, targets, lams[:, :1])


def _loss(rm, spec, p, known, w):
    def loss(theta, targets):
        pp = p._replace(E=p.E * jnp.exp(theta[0]), scale=p.scale * jnp.exp(theta[1]))
        lam, markers, res = bt.differentiable_estimate_batch(rm, spec, pp, targets, known, chunk=2)
        return jnp.sum(lam[:, 1] ** 2) + 1e3 * jnp.sum(w * markers), res
    return loss


def test_batch_implicit_gradients_match_central_differences(finger_case):
    _, p, spec, rm, lams, targets, _ = finger_case
    # converged far below the step the differences take (the estimator's default stops at 1e-6)
    T, K = jnp.asarray(targets), jnp.asarray(lams[:, :1])
    w = jnp.asarray(np.random.default_rng(0).normal(size=(5, rm.full.effectors["markers"][0].shape[0], 3)))
    loss = _loss(rm, tight(spec), p, K, w)
    theta = jnp.array([0.1, -0.05])  # away from the training material: exact in E and s
    (_, res), (g_theta, g_t) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(theta, T)
    assert np.all(np.asarray(res.status) == inv.CONVERGED)
    f = jax.jit(lambda th, t: loss(th, t)[0])
    for i, h in ((0, 1e-5), (1, 1e-5)):
        e = jnp.zeros(2).at[i].set(h)
        fd = float(f(theta + e, T) - f(theta - e, T)) / (2 * h)
        assert abs(fd - float(g_theta[i])) <= 1e-5 * abs(fd)
    d = jnp.asarray(np.random.default_rng(1).normal(size=T.shape)) * 1e-3
    fd = float(f(theta, T + 1e-4 * d) - f(theta, T - 1e-4 * d)) / 2e-4
    assert abs(fd - float(jnp.sum(g_t * d))) <= 1e-5 * abs(fd)


def test_batch_gradients_agree_with_the_full_model(finger_case):
    model, p, spec, rm, lams, targets, _ = finger_case
    full_spec = dataclasses.replace(spec, qp="clarabel")
    k = 2
    T, K = jnp.asarray(targets[k:k + 1]), jnp.asarray(lams[k:k + 1, :1])

    def force_batch(theta, t):
        pp = p._replace(E=p.E * jnp.exp(theta[0]), scale=p.scale * jnp.exp(theta[1]))
        return bt.differentiable_estimate_batch(rm, spec, pp, t, K)[0][0, 1]

    def force_full(theta, t):
        pp = p._replace(E=p.E * jnp.exp(theta[0]), scale=p.scale * jnp.exp(theta[1]))
        return inv.differentiable_estimate(model, full_spec, pp, t[0], K[0])[0][1]

    theta = jnp.zeros(2)
    gb = jax.grad(force_batch, argnums=(0, 1))(theta, T)
    gf = jax.grad(force_full, argnums=(0, 1))(theta, T)
    # within the reduced model's own error (its force is within 1-2 % of the full model's)
    assert np.allclose(np.asarray(gb[0]), np.asarray(gf[0]), rtol=3e-2)
    assert float(jnp.linalg.norm(gb[1] - gf[1])) < 3e-2 * float(jnp.linalg.norm(gf[1]))


@pytest.fixture(scope="module")
def strip_case():
    """The default (graded) strip pushed by two pads the estimator does not have (at 50 and
    100 mm), through a loading cycle in the working range, as experiments.bench_estimate."""
    dev, g = dv.load("strip"), pm.StripGeometry()
    extra = tuple(fj.Pad(f"t{x}mm", (x * 1e-3, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius) for x in (50, 100))
    strip = fj.build_model(dv.device_mesh(dev), dev.material.law, pads=dev.pads + extra)
    p = dv.device_params(strip, dev)
    spec = dv.device_spec(strip, dev, p, qp="jax")
    rm = rd.build_reduced(strip, spec, p, **dv.reduced_training(dev), progress=False)
    s = np.linspace(0, 2 * np.pi, 32)
    f = 0.5 * pm.strip_nominal_force() * np.stack([np.sin(s), -0.6 * np.sin(2 * s + 0.5)], 1)
    i = [strip.static.pad_names.index(n) for n in ("t50mm", "t100mm")]
    U = [fj.solve_full(strip, p._replace(forces=p.forces.at[jnp.asarray(i)].set(jnp.asarray(fk))))[1] for fk in f]
    targets = np.array([np.asarray(inv.readout(strip, spec, u)) for u in U])
    markers = np.array([np.asarray(fj.effector_positions(strip, u, "markers")) for u in U])
    return strip, p, spec, rm, targets, markers


def test_batch_converges_on_every_strip_frame(strip_case):
    """The slender strip: a frame whose nearest snapshot holds a much larger load must still
    converge (damped steps), and its markers are the reduced model's, near the truth."""
    strip, p, spec, rm, targets, markers = strip_case
    length = float(np.ptp(np.asarray(strip.nodes)[:, 0]))
    out = bt.estimate_batch(rm, spec, p, targets)
    assert np.all(np.asarray(out.status) == inv.CONVERGED), np.asarray(out.status)
    assert float(np.abs(np.asarray(out.markers) - markers).max()) < 1e-3 * length
    # predictors only far out (16, uniform in the whole training box): every first step overshoots
    far = rd.with_predictors(rm, spec, p, rd.sample_actuation(spec, 16, dv.reduced_training(dv.load("strip"))["fraction"]))
    out_far = bt.estimate_batch(far, spec, p, targets)
    assert np.all(np.asarray(out_far.status) == inv.CONVERGED), np.asarray(out_far.status)
    assert float(np.abs(np.asarray(out_far.markers - out.markers)).max()) < 1e-6 * length


def test_batch_converges_on_a_tilted_strip(strip_case):
    """Under its own weight in the bending plane (a mount tilted 3 deg) the slender strip sags
    further than a frame's Newton budget reaches from the (weightless) snapshots: the batch
    settles its predictors under the load first, and its estimates are the sequential reduced
    estimator's (which starts from rest)."""
    strip, p, spec, rm, targets, _ = strip_case
    g = 9.81 * np.sin(np.deg2rad(3.0))
    tilted = p._replace(gravity=jnp.array([0.0, 0.0, -g]))
    out = bt.estimate_batch(rm, spec, tilted, targets[::4])
    assert np.all(np.asarray(out.status) == inv.CONVERGED), np.asarray(out.status)
    length = float(np.ptp(np.asarray(strip.nodes)[:, 0]))
    for k in (0, 3, 6):
        one = inv.estimate(rm, spec, tilted, targets[4 * k], [])
        assert int(one.status) == inv.CONVERGED
        assert float(np.abs(np.asarray(one.markers - out.markers[k])).max()) < 1e-6 * length
    # the load changes the answer: the untilted estimates differ by more than the tolerance
    flat = bt.estimate_batch(rm, spec, p, targets[::4])
    assert float(np.abs(np.asarray(flat.lam - out.lam)).max()) > 1e-4 * float(np.abs(np.asarray(flat.lam)).max())


_SHARDED = """
import pickle, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from fem_jax import batch as bt
rm, spec, p, T = pickle.load(open(sys.argv[1], "rb"))
assert len(jax.devices()) == 2, jax.devices()
out = bt.estimate_batch(rm, spec, p, T)
g = jax.grad(lambda E, t: jnp.nansum(bt.differentiable_estimate_batch(rm, spec, p._replace(E=E), t, jnp.zeros((len(t), 0)))[1]),
             argnums=(0, 1))(p.E, jnp.asarray(T))
np.savez(sys.argv[2], lam=out.lam, markers=out.markers, status=out.status, gE=g[0], gT=g[1])
"""


def test_batch_sharded_over_two_devices_gives_the_same_results(strip_case, tmp_path):
    """XLA_FLAGS=--xla_force_host_platform_device_count=2: the frames are split over two CPU
    devices (jax.shard_map), an odd count so one device's share is padded."""
    import os
    import pickle
    import subprocess
    import sys
    _, p, spec, rm, targets, _ = strip_case
    T = targets[:7]
    with open(tmp_path / "case.pkl", "wb") as fh:
        pickle.dump((rm, spec, p, T), fh)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", _SHARDED, str(tmp_path / "case.pkl"), str(tmp_path / "out.npz")],
                   check=True, env=env, timeout=600)
    two = np.load(tmp_path / "out.npz")
    one = bt.estimate_batch(rm, spec, p, T)
    g = jax.grad(lambda E, t: jnp.nansum(bt.differentiable_estimate_batch(rm, spec, p._replace(E=E), t,
                                                                          jnp.zeros((len(t), 0)))[1]),
                 argnums=(0, 1))(p.E, jnp.asarray(T))
    assert np.array_equal(two["status"], np.asarray(one.status))
    assert np.allclose(two["lam"], np.asarray(one.lam), rtol=1e-12, atol=1e-15)
    assert np.allclose(two["markers"], np.asarray(one.markers), rtol=1e-12, atol=1e-15)
    assert np.allclose(two["gE"], float(g[0]), rtol=1e-10) and np.allclose(two["gT"], np.asarray(g[1]), rtol=1e-10, atol=1e-12)


def test_box_qp_active_set_is_the_enumerated_minimiser():
    """The batched estimator's QP (primal-dual active set, stopping when its active set
    repeats) against the exact enumeration of every face, on random convex box QPs with
    bounds active, inactive and pinned."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        n = int(rng.integers(1, 6))
        A = rng.normal(size=(n, n))
        P = A @ A.T + 0.1 * np.eye(n)
        q = rng.normal(size=n) * 3.0
        lb = -rng.uniform(0.1, 1.0, n)
        ub = rng.uniform(0.1, 1.0, n)
        pin = rng.uniform(size=n) < 0.2
        ub[pin] = lb[pin]
        x, ok = bt.solve_box_qp_pdas(jnp.asarray(P), jnp.asarray(q), jnp.asarray(lb), jnp.asarray(ub))
        x_ref, ok_ref = inv.solve_box_qp_jax(jnp.asarray(P), jnp.asarray(q), jnp.asarray(lb), jnp.asarray(ub))
        assert bool(ok) and bool(ok_ref)
        assert np.allclose(np.asarray(x), np.asarray(x_ref), atol=1e-9)


def test_batch_mapped_frames_equal_vmapped_chunks(strip_case):
    """One frame a chunk maps the frame function itself; several vmap it: the same estimates."""
    strip, p, spec, rm, targets, _ = strip_case
    one = bt.estimate_batch(rm, spec, p, targets[:7], chunk=1)
    three = bt.estimate_batch(rm, spec, p, targets[:7], chunk=3)  # the last chunk padded
    assert np.array_equal(np.asarray(one.status), np.asarray(three.status))
    assert np.allclose(np.asarray(one.lam), np.asarray(three.lam), rtol=1e-10, atol=1e-14)
    assert np.allclose(np.asarray(one.markers), np.asarray(three.markers), rtol=1e-10, atol=1e-14)
