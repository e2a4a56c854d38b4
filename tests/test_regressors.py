"""Sensor regressors (calibration/regressors.py): shapes, dropout, normalisation, gradients, training,
windows. Small synthetic data only (no FEM, no dataset): fast and deterministic."""
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibration import regressors as rg

N_SEG, WINDOW = 8, 5


def _finger_data(n=256, seed=0):
    """Resistances [ohm] from 2 latent inputs (ratios ~0.45-2.2x), targets a smooth nonlinear
    function of the log-resistances, on the finger's scale [m]."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (n, 2))
    log_r = np.log(100.0) + 0.4 * s @ rng.normal(size=(2, N_SEG))
    y = 0.01 * np.tanh((log_r - np.log(100.0)) @ rng.normal(size=(N_SEG, 16)))
    return np.exp(log_r), y


def _strip_data(n=300, seed=1):
    """A smooth resistance sequence [ohm] and its windows; targets [rad] depend on the newest
    frame and on its change from the previous one (the CNN has to use time)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    phase = rng.uniform(0, 2 * np.pi, N_SEG)
    log_r = np.log(100.0) + 0.3 * np.sin(t[:, None] * rng.uniform(0.5, 2.0, N_SEG) + phase)
    A, B = rng.normal(size=(N_SEG, 8)), rng.normal(size=(N_SEG, 8))
    d = np.diff(log_r, axis=0, prepend=log_r[:1])
    y_seq = 0.5 * np.tanh((log_r - np.log(100.0)) @ A + 5.0 * d @ B)
    return rg.windows(np.exp(log_r), WINDOW), y_seq[WINDOW - 1:]


@pytest.fixture(scope="module")
def finger():
    x, y = _finger_data()
    return rg.init_finger_mlp(jax.random.PRNGKey(0), norm=rg.fit_normalisation(x, y)), x, y


@pytest.fixture(scope="module")
def strip():
    x, y = _strip_data()
    return rg.init_strip_cnn(jax.random.PRNGKey(1), norm=rg.fit_normalisation(x, y)), x, y


def test_output_shapes_and_dtype(finger, strip):
    for params, x, y in (finger, strip):
        out = rg.apply(params, x[:7])
        assert out.shape == (7, y.shape[1]) and out.dtype == jnp.float64
    assert strip[0].out.w.shape == ((WINDOW - 2) * (N_SEG - 2) * 32, 8)  # 'VALID' padding
    p = rg.init_strip_cnn(jax.random.PRNGKey(2), n_seg=6, window=4, n_out=3, filters=4)
    assert rg.apply(p, np.full((2, 4, 6), 100.0)).shape == (2, 3)
    assert [layer.w.shape for layer in finger[0].layers] == [(N_SEG, 32), (32, 16), (16, 16)]  # the paper's
    with pytest.raises(ValueError, match="expects x of shape"):
        rg.apply(strip[0], finger[1][:3])  # a finger input to the strip CNN
    with pytest.raises(ValueError, match="expects x of shape"):
        rg.apply(finger[0], finger[1][0])  # unbatched


@partial(jax.jit, static_argnames="n_keys")
def _train_outputs(params, x, n_keys):
    """apply in training mode with n_keys keys: (n_keys, batch, n_out); one compiled program per rig
    (keys folded in inside it: random programs are what is slow to compile on a CPU)."""
    base = jax.random.PRNGKey(10)
    return jax.vmap(lambda i: rg.apply(params, x, key=jax.random.fold_in(base, i), train=True))(jnp.arange(n_keys))


def test_dropout_off_at_eval_on_in_training(finger, strip):
    n_keys = 2000
    for params, x, _ in (finger, strip):
        x = x[:4]
        ev = rg.apply(params, x)
        np.testing.assert_array_equal(ev, rg.apply(params, x, key=jax.random.PRNGKey(0)))  # a key alone: off
        outs = _train_outputs(params, x, n_keys)
        assert not np.allclose(outs[0], outs[1]) and not np.allclose(outs[0], ev)
        np.testing.assert_array_equal(outs, _train_outputs(params, x, n_keys))  # deterministic given the keys
        with pytest.raises(ValueError, match="PRNG key"):
            rg.apply(params, x, train=True)
        if isinstance(params, rg.StripCNN):
            # inverted scaling: the strip's dropout feeds the (linear) output layer, so averaged over
            # masks the training output is the eval output, only with the 1 / (1 - rate) scaling
            mean, se = outs.mean(axis=0), outs.std(axis=0) / np.sqrt(n_keys)
            assert np.all(np.abs(mean - ev) < 5 * se + 1e-12)
            assert np.mean(np.abs(mean - (1 - rg.STRIP_DROPOUT) * ev)) > 10 * se.mean()  # not unscaled


def test_fit_normalisation_standardises():
    x, y = _finger_data(seed=4)
    norm = rg.fit_normalisation(x, y)
    z = (np.log(x) - norm.x_mean) / norm.x_std
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(z.std(axis=0), 1.0, rtol=1e-12)
    np.testing.assert_allclose(norm.y_mean, y.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(norm.y_std, y.std(axis=0), rtol=1e-12)
    # windows: pooled per segment over samples and time slots
    xw, yw = _strip_data(seed=5)
    nw = rg.fit_normalisation(xw, yw)
    zw = (np.log(xw) - nw.x_mean) / nw.x_std
    assert nw.x_mean.shape == (N_SEG,)
    np.testing.assert_allclose(zw.reshape(-1, N_SEG).mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(zw.reshape(-1, N_SEG).std(axis=0), 1.0, rtol=1e-12)
    # degenerate spreads: a constant segment gets std 1, a constant target the floor
    x2, y2 = x.copy(), y.copy()
    x2[:, 3], y2[:, 0] = 120.0, 0.0
    n2 = rg.fit_normalisation(x2, y2)
    assert n2.x_std[3] == 1.0 and n2.y_std[0] == pytest.approx(1e-6 * y2.std(axis=0).max())
    with pytest.raises(ValueError, match="> 0"):
        rg.fit_normalisation(-x, y)


def test_outputs_denormalised_and_inputs_standardised(finger, strip):
    for params, x, y in (finger, strip):
        norm = params.norm
        last = params.layers[-1] if isinstance(params, rg.FingerMLP) else params.out
        zero = last._replace(w=jnp.zeros_like(last.w))
        def with_last(layer):
            if isinstance(params, rg.FingerMLP):
                return params._replace(layers=params.layers[:-1] + (layer,))
            return params._replace(out=layer)
        np.testing.assert_array_equal(rg.apply(with_last(zero._replace(b=jnp.zeros_like(last.b))), x[:5]),
                                      np.broadcast_to(norm.y_mean, (5, y.shape[1])))
        np.testing.assert_allclose(rg.apply(with_last(zero._replace(b=jnp.ones_like(last.b))), x[:5]),
                                   np.broadcast_to(norm.y_mean + norm.y_std, (5, y.shape[1])), rtol=1e-14)
        # log features, standardised: scaling every resistance by c is undone by shifting x_mean by log c
        shifted = params._replace(norm=norm._replace(x_mean=norm.x_mean + np.log(1.7)))
        np.testing.assert_allclose(rg.apply(shifted, 1.7 * x[:5]), rg.apply(params, x[:5]), rtol=1e-12)
        assert not np.allclose(rg.apply(params, 1.7 * x[:5]), rg.apply(params, x[:5]))


def _fd_check(params, x, y, entries):
    loss = jax.jit(lambda p: rg.mse_loss(p, x, y))  # one compile for all the evaluations below
    g = jax.jit(jax.grad(loss))(params)
    # the normalisation is data: no gradient
    assert all(np.all(leaf == 0) for leaf in jax.tree_util.tree_leaves(g.norm))
    h = 1e-6
    p_np = jax.tree_util.tree_map(np.asarray, params)  # perturbations in numpy: no op compiles
    for path, index in entries:
        def bump(d):
            leaf = path(p_np)  # noqa: B023
            bumped = leaf.copy()
            bumped[index] += d  # noqa: B023
            return jax.tree_util.tree_map(lambda a: bumped if a is leaf else a, p_np)
        fd = (loss(bump(h)) - loss(bump(-h))) / (2 * h)
        ad = path(g)[index]
        assert abs(fd) > 1e-6, "pick an entry with a gradient"
        assert abs(ad - fd) <= 1e-6 * abs(fd), (index, ad, fd)
    # all weights at once: a random direction (zero on the normalisation)
    rng = np.random.default_rng(7)
    v = jax.tree_util.tree_map(lambda a: rng.normal(size=a.shape), p_np)
    v = v._replace(norm=jax.tree_util.tree_map(np.zeros_like, v.norm))
    step = lambda s: jax.tree_util.tree_map(lambda a, b: a + s * b, p_np, v)  # noqa: E731
    fd = (loss(step(h)) - loss(step(-h))) / (2 * h)
    ad = sum(np.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v)))
    assert abs(ad - fd) <= 1e-6 * abs(fd), (ad, fd)


def test_gradient_matches_finite_differences(finger, strip):
    p, x, y = finger
    _fd_check(p, x[:32], y[:32], [(lambda q: q.layers[0].w, (2, 5)), (lambda q: q.layers[1].b, 3),
                                   (lambda q: q.layers[2].w, (4, 9))])
    p, x, y = strip
    _fd_check(p, x[:32], y[:32], [(lambda q: q.conv.w, (1, 2, 0, 7)), (lambda q: q.conv.b, 4),
                                   (lambda q: q.out.w, (100, 3))])


@pytest.mark.parametrize("rig", ["finger", "strip"])
def test_fit_lowers_loss(rig, request):
    params, x, y = request.getfixturevalue(rig)
    params, hist = rg.fit(params, x, y, steps=400, lr=3e-3, batch=32, key=jax.random.PRNGKey(5))
    before, after = rg.mse_loss(request.getfixturevalue(rig)[0], x, y), rg.mse_loss(params, x, y)
    assert hist.shape == (400,) and np.all(np.isfinite(hist))
    assert after < before / 10, (before, after)
    # the normalisation is kept exactly
    for a, b in zip(params.norm, request.getfixturevalue(rig)[0].norm):
        np.testing.assert_array_equal(a, b)


def test_fit_deterministic_given_key(finger):
    params, x, y = finger
    # batch 32 as in test_fit_lowers_loss: the same compiled step
    runs = [rg.fit(params, x, y, steps=20, lr=1e-2, batch=32, key=jax.random.PRNGKey(k)) for k in (8, 8, 9)]
    for a, b in zip(jax.tree_util.tree_leaves(runs[0][0]), jax.tree_util.tree_leaves(runs[1][0])):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][1], runs[2][1])
    with pytest.raises(ValueError, match="batch"):
        rg.fit(params, x, y, steps=1, lr=1e-2, batch=len(x) + 1, key=jax.random.PRNGKey(0))


def test_windows_shape_and_alignment():
    R = np.arange(10 * 3, dtype=float).reshape(10, 3) + 1.0
    w = rg.windows(R, 4)
    assert w.shape == (7, 4, 3)
    for i in range(7):
        np.testing.assert_array_equal(w[i], R[i:i + 4])  # oldest first
        np.testing.assert_array_equal(w[i, -1], R[i + 3])  # aligned to the LAST sample: targets Y[3:]
    assert isinstance(rg.windows(jnp.asarray(R), 4), jax.Array)
    np.testing.assert_array_equal(rg.windows(R, 1)[:, 0], R)
    with pytest.raises(ValueError):
        rg.windows(R, 11)
    with pytest.raises(ValueError):
        rg.windows(R[0], 2)


def test_an_ensemble_is_the_mean_of_its_members_and_one_linear_network(finger, strip):
    """apply averages the members; features side by side with the stacked output layer give the
    same targets (the diagnosis' profile relies on it); the loss gradient matches central
    differences along a random direction of every member's weights."""
    for params, x, y in (finger, strip):
        members = [params] + [jax.tree_util.tree_map(lambda a, k=k: a * (1.0 + 0.1 * k), params)._replace(norm=params.norm)
                              for k in (1, 2)]
        ens = rg.ensemble(members)
        want = np.mean([rg.apply(m, x[:9]) for m in members], axis=0)
        np.testing.assert_allclose(rg.apply(ens, x[:9]), want, rtol=1e-12, atol=1e-15)
        last, H = rg.output_layer(ens), rg.features(ens, x[:9])
        assert H.shape == (9, 3 * rg.features(params, x[:9]).shape[1])
        np.testing.assert_allclose(ens.norm.y_mean + ens.norm.y_std * (H @ last.w + last.b), want, rtol=1e-12, atol=1e-15)
        assert rg.apply(ens, x[:9], key=jax.random.PRNGKey(3), train=True).shape == want.shape
        loss = jax.jit(lambda p, x=x, y=y: rg.mse_loss(p, x[:32], y[:32]))
        g = jax.grad(loss)(ens)
        rng = np.random.default_rng(4)
        v = rg.Ensemble(jax.tree_util.tree_map(lambda a: rng.normal(size=a.shape), ens.members)
                        ._replace(norm=jax.tree_util.tree_map(jnp.zeros_like, ens.members.norm)))
        step = lambda s, v=v, ens=ens: jax.tree_util.tree_map(lambda a, b: a + s * b, ens, v)  # noqa: E731
        h = 1e-6
        fd = (loss(step(h)) - loss(step(-h))) / (2 * h)
        ad = sum(np.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v)))
        assert abs(ad - fd) <= 1e-6 * abs(fd), (ad, fd)
    with pytest.raises(ValueError, match="one kind"):
        rg.ensemble([finger[0], strip[0]])


def test_an_ensemble_fit_trains_each_member_on_its_own(finger):
    params, x, y = finger
    ens = rg.ensemble([params, jax.tree_util.tree_map(lambda a: -a, params)._replace(norm=params.norm)])
    fitted, hist = rg.fit(ens, x, y, steps=20, lr=1e-2, batch=32, key=jax.random.PRNGKey(6))
    alone = [rg.fit(ens.member(k), x, y, steps=20, lr=1e-2, batch=32, key=kk)
             for k, kk in enumerate(jax.random.split(jax.random.PRNGKey(6), 2))]
    for k, (p, h) in enumerate(alone):
        for a, b in zip(jax.tree_util.tree_leaves(fitted.member(k)), jax.tree_util.tree_leaves(p)):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(hist, np.mean([h for _, h in alone], axis=0))
