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
from fem_jax import inverse as inv
from fem_jax import reduced as rd


@pytest.fixture(scope="module")
def finger_case(small_finger):
    p = fj.make_params(small_finger, E=1.37e6, nu=0.45)
    spec = dv.finger_spec(small_finger, p, pad="x20mm", qp="jax")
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
    too_hard = fj.solve_full(model, p._replace(pressure=jnp.asarray(5e3), forces=jnp.array([2.0 * dv.FINGER_MAX_FORCE])))[1]
    T = np.stack([targets[0], targets[1], np.asarray(inv.readout(model, spec, too_hard)), targets[2]])
    T[1, 0] = np.nan
    K = np.array([[lams[0, 0]], [lams[1, 0]], [5e3], [dv.FINGER_MAX_PRESSURE * 2]])
    out = bt.estimate_batch(rm, spec, p, T, K, chunk=4)
    assert [inv.Status(int(s)) for s in out.status] == [inv.Status.CONVERGED, inv.Status.BAD_INPUT,
                                                        inv.Status.POOR_FIT, inv.Status.BAD_INPUT]
    assert float(out.lam[2, 1]) <= dv.FINGER_MAX_FORCE + 1e-9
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
    tight = dataclasses.replace(spec, gn_rtol=1e-10, newton=spec.newton._replace(rtol=1e-10))
    T, K = jnp.asarray(targets), jnp.asarray(lams[:, :1])
    w = jnp.asarray(np.random.default_rng(0).normal(size=(5, rm.full.effectors["markers"][0].shape[0], 3)))
    loss = _loss(rm, tight, p, K, w)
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
