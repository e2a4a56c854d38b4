"""Sensor regressors of the reference paper: resistances [ohm] -> shape vector, as pure JAX functions.

- strip: a CNN on the last `window` = 5 resistance vectors (a (time, segment) image, oldest row
  first): conv 3x3 with 32 filters, ReLU, dropout 0.5, flatten, dense to the 8 sensor-point
  orientations [rad];
- finger: an MLP on the current resistances only: dense 32 ReLU, dropout 0.2, dense 16 ReLU,
  dropout 0.2, dense to the (x, z) positions of the 8 sensor points, (x0, z0, x1, z1, ...) [m].

Parameters are explicit pytrees (NamedTuples of arrays; `StripCNN`, `FingerMLP`), the functions pure
(`apply(params, x, ...)`, jitted), in the style of optax: everything is differentiable with `jax.grad`
(calibration fits these jointly with a Young's modulus through the FEM) and follows the default
float dtype (float64 under jax_enable_x64).

Features and normalisation (one convention, everywhere):
- the input features are log-resistances, log(R / 1 ohm): the resistance ratios span 0.9-2.5x, and a
  gauge's response is closer to multiplicative than additive, so log makes the features' spread
  even across segments and operating points;
- a `Normalisation` travels inside the parameters: per-segment mean/std of the log-resistances and
  per-component mean/std of the targets, fitted from training data by `fit_normalisation`. `apply`
  standardises its input with it and de-normalises its output, so it takes ohm and returns SI
  targets. The normalisation is data, not a trainable weight: `apply` stops its gradient, so
  `jax.grad` gives it zeros and `fit` (adam: zero gradient -> zero step) leaves it untouched.
- the loss (`mse_loss`) is the mean squared error in normalised target units (dimensionless): each
  output component weighs by its training spread, and the loss scale is the same for both rigs.

Dropout: inverted (kept activations scaled by 1 / (1 - rate) in training), so evaluation is the
plain network; active only with train=True, which needs a PRNG key.
"""
from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

__all__ = [
    "FINGER_DROPOUT", "STRIP_DROPOUT", "Conv", "Dense", "Ensemble", "FingerMLP", "Normalisation", "StripCNN",
    "apply", "ensemble", "features", "fit", "fit_normalisation", "identity_normalisation", "init_finger_mlp", "init_strip_cnn",
    "listed", "mse_loss", "nonfinite_samples", "output_layer", "windows",
]

STRIP_DROPOUT = 0.5  # after the conv layer (the paper's)
FINGER_DROPOUT = 0.2  # after each hidden layer (the paper's)
_KERNEL = (3, 3)  # conv kernel over (time, segment)


class Normalisation(NamedTuple):
    """Standardisation of features and targets; stored with (and applied inside) the parameters.

    x_mean, x_std: (n_seg,) mean and std of the log-resistance features log(R / 1 ohm) [-], per
      segment (pooled over samples and, for windows, over the time slots).
    y_mean, y_std: (n_out,) mean and std of the targets, per component [target units: rad or m].
    """
    x_mean: jax.Array
    x_std: jax.Array
    y_mean: jax.Array
    y_std: jax.Array


class Dense(NamedTuple):
    """A dense layer: w (n_in, n_out), b (n_out,)."""
    w: jax.Array
    b: jax.Array


class Conv(NamedTuple):
    """A 2D convolution over the (time, segment) image: w (3, 3, 1, filters) [HWIO], b (filters,)."""
    w: jax.Array
    b: jax.Array


class StripCNN(NamedTuple):
    """Strip regressor: `conv` then `out`, a Dense (filters (window-2)(n_seg-2), n_out)."""
    norm: Normalisation
    conv: Conv
    out: Dense


class FingerMLP(NamedTuple):
    """Finger regressor: `layers`, Dense layers; ReLU and dropout after all but the last."""
    norm: Normalisation
    layers: tuple[Dense, ...]


class Ensemble(NamedTuple):
    """K regressors of one kind trained alike from K initial weights, their outputs averaged.

    members: a StripCNN or FingerMLP whose every leaf has a leading axis (K,), the normalisation
    included (the same for every member: it is fitted from the data, not trained). Averaging cuts
    the part of a network's held-out error that depends on its training key alone (its init and
    minibatch order): on the strip that part is as large as the error's spread over recordings.
    Since the output layers are linear, the average is itself one network whose features are the
    members' side by side (`features`) and whose output layer is theirs stacked over K
    (`output_layer`): the diagnosis' profile of the output layer sees one regressor either way.
    """
    members: StripCNN | FingerMLP

    @property
    def norm(self) -> Normalisation:
        return jax.tree_util.tree_map(lambda a: a[0], self.members.norm)

    @property
    def size(self) -> int:
        return int(self.members.norm.x_mean.shape[0])

    def member(self, k: int) -> StripCNN | FingerMLP:
        return jax.tree_util.tree_map(lambda a: a[k], self.members)


def ensemble(members) -> Ensemble:
    """The Ensemble of a sequence of regressors of one kind and shape (each a StripCNN or FingerMLP)."""
    members = list(members)
    kinds = {type(m) for m in members}
    if not members or len(kinds) != 1 or not kinds <= {StripCNN, FingerMLP}:
        raise ValueError(f"ensemble: needs one or more StripCNN or FingerMLP of one kind, got "
                         f"{[type(m).__name__ for m in members]}")
    shapes = {tuple(np.shape(a) for a in jax.tree_util.tree_leaves(m)) for m in members}
    if len(shapes) != 1:
        raise ValueError("ensemble: the members' layer shapes differ")
    return Ensemble(jax.tree_util.tree_map(lambda *a: jnp.stack(a), *members))


def identity_normalisation(n_seg: int, n_out: int) -> Normalisation:
    """Normalisation that leaves log-resistances and targets as they are (the default of the inits)."""
    return Normalisation(jnp.zeros(n_seg), jnp.ones(n_seg), jnp.zeros(n_out), jnp.ones(n_out))


def fit_normalisation(x, y) -> Normalisation:
    """Normalisation fitted from training data.

    x: (..., n_seg) resistances [ohm], > 0: (n, n_seg) for the finger, (n, window, n_seg) for the
      strip; statistics of log(x) per segment, pooled over all leading axes (every time slot of a
      window is then standardised alike, as the conv's weights are shared along time).
    y: (n, n_out) targets [rad or m].

    Degenerate spreads: a constant input feature gets std 1 (it carries no information; a larger
    scale keeps a later deviation from being blown up); a target component whose std is below 1e-6
    of the largest one (e.g. a clamped base point, exactly constant) is floored there, so it is
    predicted at its mean up to 1e-6 of the others' spread: the components of one rig's target
    share one unit. Data side, run once: not traceable (checks the values).
    """
    x, y = jnp.asarray(x), jnp.asarray(y)
    if y.ndim != 2 or y.shape[0] < 2:
        raise ValueError(f"fit_normalisation: y must be (n >= 2, n_out), got {y.shape}")
    bad = nonfinite_samples(x, y)
    if len(bad):
        raise ValueError(f"fit_normalisation: non-finite resistances or targets in samples {listed(bad)}")
    if not bool(jnp.all(x > 0)):
        bad = np.flatnonzero(~np.all(np.asarray(x).reshape(len(x), -1) > 0, axis=1))
        raise ValueError(f"fit_normalisation: resistances must be > 0 (log features); samples {listed(bad)}")
    return _moments(x, y)


def nonfinite_samples(*arrays) -> np.ndarray:
    """Indices of the samples (rows, axis 0) where any of `arrays` (each (n, ...)) is NaN or inf."""
    bad = np.zeros(len(arrays[0]), bool)
    for a in arrays:
        a = np.asarray(a, float)
        bad |= ~np.isfinite(a).all(axis=tuple(range(1, a.ndim)))
    return np.flatnonzero(bad)


def listed(idx, limit: int = 10) -> str:
    """Indices for an error message: all of them, or the first `limit` and how many in all."""
    idx = [int(i) for i in idx]
    return str(idx) if len(idx) <= limit else f"{str(idx[:limit])[:-1]}, ...] ({len(idx)} in all)"


@jax.jit
def _moments(x, y):
    f = jnp.log(x).reshape(-1, x.shape[-1])
    x_std = f.std(axis=0)
    x_std = jnp.where(x_std > 1e-12, x_std, 1.0)
    y_std = y.std(axis=0)
    top = y_std.max()
    y_std = jnp.where(top > 0, jnp.maximum(y_std, 1e-6 * top), 1.0)
    return Normalisation(f.mean(axis=0), x_std, y.mean(axis=0), y_std)


def _normal_weights(key, shapes, stds):
    """Zero-mean normal arrays of the given shapes and stds, from ONE draw sliced into blocks (one
    random-bits program to compile, not one per layer: init and compile time on a CPU)."""
    sizes = [math.prod(s) for s in shapes]
    flat = jax.random.normal(key, (sum(sizes),))
    blocks = jnp.split(flat, np.cumsum(sizes)[:-1])
    return [std * b.reshape(s) for b, s, std in zip(blocks, shapes, stds)]


def _he_std(fan_in):
    # layers feeding a ReLU: keeps the activations' variance through depth
    return math.sqrt(2.0 / fan_in)


def _glorot_std(fan_in, fan_out):
    # the linear output layer
    return math.sqrt(2.0 / (fan_in + fan_out))


def init_strip_cnn(key, n_seg: int = 8, window: int = 5, n_out: int = 8, filters: int = 32, *,
                   norm: Normalisation | None = None) -> StripCNN:
    """Fresh strip CNN for inputs (batch, window, n_seg) [ohm] and targets (batch, n_out) [rad].

    Padding 'VALID': the 3x3 kernel sees only measured samples; 'SAME' would pad with zeros, which in
    normalised log units is an invented "mean resistance" at the first/last segment and the
    oldest/newest frame (and it is Keras's default, the paper's framework). The conv output is
    (window-2, n_seg-2, filters), flattened in (time, segment, filter) order: 3*6*32 = 576 for the
    defaults. norm: the normalisation (default: identity; set with `fit_normalisation` before
    training, e.g. `params._replace(norm=fit_normalisation(x, y))`).
    """
    if window < _KERNEL[0] or n_seg < _KERNEL[1]:
        raise ValueError(f"init_strip_cnn: the (window, n_seg) image must be >= {_KERNEL}, "
                         f"got {(window, n_seg)}")
    params = _init_strip_cnn(key, n_seg, window, n_out, filters)
    return params if norm is None else params._replace(norm=norm)


# jitted with the sizes static: one compiled program instead of one per random/array op
@partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _init_strip_cnn(key, n_seg, window, n_out, filters):
    n_flat = (window - _KERNEL[0] + 1) * (n_seg - _KERNEL[1] + 1) * filters
    w_conv, w_out = _normal_weights(key, [(*_KERNEL, 1, filters), (n_flat, n_out)],
                                    [_he_std(_KERNEL[0] * _KERNEL[1]), _glorot_std(n_flat, n_out)])
    return StripCNN(identity_normalisation(n_seg, n_out), Conv(w_conv, jnp.zeros(filters)),
                    Dense(w_out, jnp.zeros(n_out)))


def init_finger_mlp(key, n_seg: int = 8, n_out: int = 16, hidden: tuple[int, ...] = (32, 16), *,
                    norm: Normalisation | None = None) -> FingerMLP:
    """Fresh finger MLP for inputs (batch, n_seg) [ohm] and targets (batch, n_out) [m].

    hidden: widths of the ReLU layers (each followed by dropout 0.2 in training). norm: as in
    `init_strip_cnn`.
    """
    params = _init_finger_mlp(key, n_seg, n_out, tuple(hidden))
    return params if norm is None else params._replace(norm=norm)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _init_finger_mlp(key, n_seg, n_out, hidden):
    sizes = (n_seg, *hidden, n_out)
    shapes = list(zip(sizes[:-1], sizes[1:]))
    stds = [_he_std(a) for a, _ in shapes[:-1]] + [_glorot_std(*shapes[-1])]
    ws = _normal_weights(key, shapes, stds)
    return FingerMLP(identity_normalisation(n_seg, n_out),
                     tuple(Dense(w, jnp.zeros(w.shape[1])) for w in ws))


def _dropout(h, rate, u):
    """Inverted dropout of h given uniforms u in [0, 1) of h's shape (a unit is kept where u >= rate);
    u None: off (evaluation)."""
    if u is None:
        return h
    return jnp.where(u >= rate, h / (1.0 - rate), 0.0)


def _standardise(norm: Normalisation, x):
    return (jnp.log(x) - norm.x_mean) / norm.x_std


def _strip_features(p: StripCNN, z, key, train):
    # z: (batch, window, n_seg) normalised -> (batch, n_flat) the output layer's inputs
    h = jax.lax.conv_general_dilated(z[..., None], p.conv.w, window_strides=(1, 1), padding="VALID",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    h = jax.nn.relu(h + p.conv.b)
    h = _dropout(h, STRIP_DROPOUT, jax.random.uniform(key, h.shape) if train else None)
    return h.reshape(h.shape[0], -1)


def _finger_features(p: FingerMLP, z, key, train):
    # z: (batch, n_seg) normalised -> (batch, last hidden width) the output layer's inputs
    hidden = p.layers[:-1]
    widths = [layer.b.shape[0] for layer in hidden]
    if train:  # one draw for all the dropout layers, split per layer (one random program to compile)
        us = jnp.split(jax.random.uniform(key, (z.shape[0], sum(widths))), np.cumsum(widths)[:-1], axis=1)
    else:
        us = [None] * len(hidden)
    for layer, u in zip(hidden, us):
        z = _dropout(jax.nn.relu(z @ layer.w + layer.b), FINGER_DROPOUT, u)
    return z


def output_layer(params: StripCNN | FingerMLP | Ensemble) -> Dense:
    """The regressor's last (linear) layer: targets = y_mean + y_std * (features @ w + b). An
    Ensemble's: its members' stacked along the features, (K n_features, n_out), over K (the mean)."""
    if isinstance(params, Ensemble):
        last = output_layer(params.members)
        k, n_feat, n_out = last.w.shape
        return Dense(last.w.reshape(k * n_feat, n_out) / k, jnp.mean(last.b, axis=0))
    return params.out if isinstance(params, StripCNN) else params.layers[-1]


def features(params: StripCNN | FingerMLP | Ensemble, x) -> jax.Array:
    """The inputs (batch, n_features) of the output layer for resistances x (as for `apply`),
    dropout off: the part of the regressor the diagnosis holds fixed while it refits the
    output layer. An Ensemble's: its members' side by side, (batch, K n_features)."""
    _check_input(params, x)
    if isinstance(params, Ensemble):
        H = jax.vmap(lambda p: features(p, x))(params.members)  # (K, batch, n_features)
        return jnp.moveaxis(H, 0, 1).reshape(x.shape[0], -1)
    norm = jax.tree_util.tree_map(jax.lax.stop_gradient, params.norm)
    forward = _strip_features if isinstance(params, StripCNN) else _finger_features
    return forward(params, _standardise(norm, x), None, False)


def _check_input(params, x):
    if isinstance(params, Ensemble):
        return _check_input(params.member(0), x)
    n_seg = params.norm.x_mean.shape[0]
    if isinstance(params, StripCNN):
        kt, ks = _KERNEL
        n_flat, filters = params.out.w.shape[0], params.conv.w.shape[-1]
        window = n_flat // ((n_seg - ks + 1) * filters) + kt - 1
        want = (window, n_seg)
    elif isinstance(params, FingerMLP):
        want = (n_seg,)
    else:
        raise TypeError(f"apply: params must be a StripCNN, a FingerMLP or an Ensemble, got {type(params).__name__}")
    if x.ndim != len(want) + 1 or x.shape[1:] != want:
        raise ValueError(f"apply: {type(params).__name__} expects x of shape (batch, *{want}), got {x.shape}")


@partial(jax.jit, static_argnames="train")  # compiled once per shape; inlined when called under jit
def apply(params: StripCNN | FingerMLP | Ensemble, x, *, key=None, train: bool = False) -> jax.Array:
    """Predicted shape targets from resistances; the one entry point for both regressors.

    params: a StripCNN (x: (batch, window, n_seg), the last `window` resistance vectors, oldest
      first; see `windows`) or a FingerMLP (x: (batch, n_seg), the current resistances) [ohm], or
      an Ensemble of either (the mean of its members' outputs; dropout drawn per member).
    key: PRNG key for dropout, needed when train=True; train: dropout on (training) or off.
    Returns (batch, n_out) targets in SI: strip orientations [rad], finger (x, z) positions [m].
    """
    _check_input(params, x)
    if train and key is None:
        raise ValueError("apply: train=True needs a PRNG key for dropout")
    if isinstance(params, Ensemble):
        keys = jax.random.split(key if train else jax.random.PRNGKey(0), params.size)
        return jnp.mean(jax.vmap(lambda p, k: apply(p, x, key=k, train=train))(params.members, keys), axis=0)
    norm = jax.tree_util.tree_map(jax.lax.stop_gradient, params.norm)  # data, not a weight
    z = _standardise(norm, x)
    forward = _strip_features if isinstance(params, StripCNN) else _finger_features
    last = output_layer(params)
    return norm.y_mean + norm.y_std * (forward(params, z, key, train) @ last.w + last.b)


def mse_loss(params: StripCNN | FingerMLP | Ensemble, x, y, key=None, train: bool = False) -> jax.Array:
    """Mean squared error in normalised target units [-]: mean over batch and components of
    ((apply(params, x) - y) / y_std)^2. x as for `apply`, y (batch, n_out) SI targets."""
    r = (apply(params, x, key=key, train=train) - y) / jax.lax.stop_gradient(params.norm.y_std)
    return jnp.mean(r ** 2)


def fit(params: StripCNN | FingerMLP | Ensemble, x, y, steps: int, lr: float, batch: int, key,
        progress: bool = False) -> tuple[StripCNN | FingerMLP | Ensemble, np.ndarray]:
    """Train with adam on minibatches (dropout on); pure and deterministic given `key`. An
    Ensemble's members are trained one by one, each on its own loss, with keys split from `key`
    (the history is their mean).

    Minibatches: epochs of a fresh random permutation of the n samples, n // batch full batches each
    (the remainder differs between epochs, so no sample is left out for long). The normalisation in
    `params` is kept as is (zero gradient): set it with `fit_normalisation` before.
    x (n, ...) [ohm], y (n, n_out) SI; steps, lr (adam's step size), batch <= n.
    Returns the trained params and the loss history (steps,): each step's minibatch training loss
    (with dropout) in normalised units, as `mse_loss`.
    Raises ValueError, never returns NaN weights: on non-finite samples (before training, naming
    them) and on a non-finite training loss (the step size diverged; naming the first step).
    """
    if isinstance(params, Ensemble):  # members trained apart (one jointly trained mean is one wide net)
        fitted = [fit(params.member(k), x, y, steps, lr, batch, kk, progress)
                  for k, kk in enumerate(jax.random.split(key, params.size))]
        return ensemble([p for p, _ in fitted]), np.mean([h for _, h in fitted], axis=0)
    x, y = jnp.asarray(x), jnp.asarray(y)
    n = x.shape[0]
    if y.shape[0] != n:
        raise ValueError(f"fit: x and y have {n} and {y.shape[0]} samples")
    if not 1 <= batch <= n:
        raise ValueError(f"fit: batch must be in 1..{n}, got {batch}")
    bad = nonfinite_samples(x, y)
    if len(bad):
        raise ValueError(f"fit: non-finite features or targets in samples {listed(bad)}")
    k_perm, k_drop = jax.random.split(key)
    opt_state = optax.adam(lr).init(params)
    losses, every = [], max(1, steps // 10)
    for i in range(steps):
        params, opt_state, loss = _train_step(params, opt_state, i, x, y, k_perm, k_drop, lr, batch)
        losses.append(loss)  # stays on the device: no sync per step
        if progress and (i % every == 0 or i == steps - 1):
            print(f"fit: step {i + 1}/{steps}  loss {float(loss):.4g}", flush=True)
    history = np.asarray(jnp.stack(losses)) if losses else np.empty(0)
    bad = np.flatnonzero(~np.isfinite(history))
    if len(bad):  # the data are finite (checked above): adam diverged
        raise ValueError(f"fit: non-finite training loss from step {bad[0] + 1} of {steps} (finite data: "
                         f"the step size lr = {lr:g} diverges)")
    return params, history


# module level, lr traced: repeated fits of the same shapes (cross-validation, restarts) compile once
@partial(jax.jit, static_argnames="batch")
def _train_step(params, opt_state, i, x, y, k_perm, k_drop, lr, batch):
    # the batch is a function of the step index alone: the epoch's permutation, then its slice
    n = x.shape[0]
    per_epoch = n // batch
    perm = jax.random.permutation(jax.random.fold_in(k_perm, i // per_epoch), n)
    idx = jax.lax.dynamic_slice(perm, ((i % per_epoch) * batch,), (batch,))
    loss, g = jax.value_and_grad(mse_loss)(params, x[idx], y[idx], jax.random.fold_in(k_drop, i), True)
    opt = optax.adam(lr)
    updates, opt_state = opt.update(g, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


def windows(R, window: int = 5):
    """CNN input from a recording's resistance sequence.

    R: (n, n_seg) resistances [ohm], in time order. Returns (n - window + 1, window, n_seg):
    out[i] = R[i : i + window], oldest first, so window i belongs to sample i + window - 1 (its LAST
    frame): the matching targets are Y[window - 1:]. Same array kind as R (numpy or JAX).
    """
    R = R if isinstance(R, jax.Array) else np.asarray(R)
    if R.ndim != 2:
        raise ValueError(f"windows: R must be (n, n_seg), got {R.shape}")
    n = R.shape[0]
    if not 1 <= window <= n:
        raise ValueError(f"windows: window must be in 1..{n} (samples), got {window}")
    idx = np.arange(n - window + 1)[:, None] + np.arange(window)[None, :]
    return R[idx]
