"""Benchmark of the per-frame estimator on a smoothly varying sequence of each device.

    python -m experiments.bench_estimate [--frames 300] [--qp clarabel] [--devices strip finger]
                                         [--reduced-qp jax] [--no-reduced] [--finger-device finger_bellows]
                                         [--box-samples 16]
    python -m experiments.bench_estimate --devices finger --finger-device finger_bellows --chain-box-samples 8

Ground truth comes from the forward model on the same mesh: the finger (--finger-device: the
shipped "finger", "finger_bellows" or a device file) under a pressure ramp (0 -> 1.5/1.8 of its
nominal pressure: the paper's 1.5 of its 1.8 kPa) with a contact force rising to 5 N and back
at its nominal pad; the
strip pushed by two forces at points that are *not* the estimator's pads (x = 50 mm and
100 mm, on the opposite face, so both signs occur); the estimator uses the well-posed five of
the paper's six pads (devices.STRIP_WELL_POSED_PADS; the six's condition is reported too). Prints one JSON object per device:
device, dofs, estimate_hz (frames per second after warm-up, QP included), gauss_newton_iters
(median per frame), tip_error_pct (mean tip-marker error / tip distance to the base point),
force_error_pct (finger: mean |F_est - F| / 5 N), w_condition (cond W at the last frame),
qp_backend, frames, status counts, and a profile of one frame's parts (ms).

Each device then gets a second row, "<device> (reduced)": the same sequence, spec and truth
estimated on a reduced-order model of the same mesh (`fem_jax.reduced`: POD + ECSW, trained on
full-order equilibria at actuation samples uniform in the estimator's box -- the strip's
shrunk to its working range -- never on the sequence), with its modes, kept quadrature
points, training time, its estimate's distance to the full model's (tip, force) along the
sequence, and over the estimator's whole box (`fem_jax.reduced.error_over_box`, --box-samples
actuation values off the training samples: box_markers_max_pct_of_length, box_force_max_pct_of_5N).

A third row, "<device> (reduced, batched)", runs the batched reduced chain (`fem_jax.batch`)
on the sequence resampled to --batch-frames frames (targets interpolated between the truth
frames): batch_fps (forward, after compile), batch_compile_s, batch_peak_rss_mb (the process'
peak resident memory during the call), batch_grad_s (value and gradient of the mean-squared
marker (+ force / 5 N) loss over the converged frames w.r.t. log E, log s and every target
vector), and its markers' / force's distance to the full estimator's on 20 spread frames (% of
the length, % of 5 N). With XLA_FLAGS=--xla_force_host_platform_device_count=2 the batch is
sharded over two CPU devices (`jax_devices` in the row), one per core.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import fem_jax as fj  # noqa: E402
from fem_jax import devices as dv  # noqa: E402
from fem_jax import parametric as pm  # noqa: E402
from fem_jax import inverse as inv  # noqa: E402
from fem_jax.model import Pad  # noqa: E402
from fem_jax.solver import canonical_params  # noqa: E402


def _truth_sequence(model, params_of_frame, frames):
    """Forward solves along the sequence (warm-started): nodal displacements (T, n_nodes, 3)."""
    U, u = [], None
    for k in tqdm(range(frames), desc="ground truth", unit="frame", file=sys.stderr):
        res = fj.equilibrium(model, params_of_frame(k), u0=u)
        if not bool(res.converged):
            raise RuntimeError(f"ground-truth frame {k} did not converge")
        u = res.u
        U.append(fj.full_displacement(model, u))
    return U


def _timed_sequence(model, spec, params, targets, known):
    inv.estimate(model, spec, params, targets[0], known[0])  # warm-up compile
    results, prev = [], None
    t = time.perf_counter()
    for k in tqdm(range(len(targets)), desc="estimate", unit="frame", file=sys.stderr):
        prev = inv.estimate(model, spec, params, targets[k], known[k], previous=prev)
        prev.u.block_until_ready()
        results.append(prev)
    return results, time.perf_counter() - t


def _profile(model, spec, params, u):
    """Milliseconds of one frame's parts at state u: tangent assembly, one factorisation +
    solve, W (factorisation + back-solves), the QP."""
    from fem_jax import linsolve
    ms = lambda f: (f(), 1e3 * min(_t(f) for _ in range(3)))[1]
    K = jax.jit(lambda u: fj.tangent_values(model, u, params))
    S = jax.jit(lambda k, b: linsolve.solve(model.static, k, b))
    Wf = jax.jit(lambda u: inv.effector_response(model, spec, params, u)[1])
    d, W, _ = inv.effector_response_jit(model, spec, params, u)
    P, q = inv.qp_objective_terms(spec, W, jnp.zeros_like(d), inv.actuation_of(model, spec, params),
                                  inv.regulariser_weights(spec, params))
    lb, ub = jnp.asarray(spec.lower), jnp.asarray(spec.upper)
    k = K(u)
    return dict(tangent_ms=round(ms(lambda: K(u).block_until_ready()), 2),
                # a fresh perturbation each call: the solver would otherwise reuse its factorisation
                factor_solve_ms=round(ms(lambda: S(k * (1 + 1e-12 * np.random.rand()), -u).block_until_ready()), 2),
                W_ms=round(ms(lambda: Wf(u).block_until_ready()), 2),
                qp_ms=round(ms(lambda: inv.solve_box_qp(P, q, lb, ub, spec.qp)[0].block_until_ready()), 3))


def _t(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def _summary(device, model, spec, params, results, wall, U_true, extra=None):
    tip_true = np.array([np.asarray(fj.effector_positions(model, U, "markers"))[-1] for U in U_true])
    tip_est = np.array([np.asarray(r.markers)[-1] for r in results])
    base = np.asarray(model.nodes)[np.asarray(model.static.mesh.node_sets["clamped"])].mean(0)
    tip_err = np.linalg.norm(tip_est - tip_true, axis=1) / np.linalg.norm(tip_true - base, axis=1)
    _, W, _ = inv.effector_response_jit(model, spec, inv.with_actuation(model, spec, params, results[-1].lam), results[-1].u)
    free = ~np.array(spec.known)
    status = np.array([int(r.status) for r in results])
    row = dict(device=device, dofs=int(model.static.n_free), estimate_hz=round(len(results) / wall, 2),
               gauss_newton_iters=float(np.median([int(r.iterations) for r in results])),
               tip_error_pct=round(100 * float(tip_err.mean()), 4), w_condition=float(np.linalg.cond(np.asarray(W)[:, free])),
               qp_backend=spec.qp, frames=len(results),
               status_counts={inv.STATUS_NAMES[s]: int((status == s).sum()) for s in np.unique(status)})
    row.update(extra or {})
    return row


def _reduced_row(device, model, spec, params, targets, known, U_true, full_results, train_kw, extra_fn=None,
                 box_samples=0):
    """Train a reduced model for spec, run the same sequence on it, summarise against the
    truth, against the full model's estimates and (box_samples > 0) over the estimator's box."""
    from fem_jax import reduced as rd
    t = time.perf_counter()
    rm = rd.build_reduced(model, spec, params, **train_kw)
    train_s = time.perf_counter() - t
    results, wall = _timed_sequence(rm, spec, params, targets, known)
    tip_full = np.array([np.asarray(r.markers)[-1] for r in full_results])
    tip_red = np.array([np.asarray(r.markers)[-1] for r in results])
    length = float(np.ptp(np.asarray(model.nodes)[:, 0]))
    extra = dict(n_modes=rm.static.n_modes, n_quadrature_points=rm.static.n_points,
                 of_quadrature_points=int(model.cells.shape[0] * model.qweights.shape[1]),
                 train_s=round(train_s, 1), training_samples=rm.static.n_snapshots,
                 pod_error=rm.static.pod_error, ecsw_error=rm.static.ecsw_error,
                 tip_vs_full_estimate_pct_of_length=round(100 * float(np.linalg.norm(tip_red - tip_full, axis=1).max()) / length, 5))
    extra.update(extra_fn(results) if extra_fn else {})
    if box_samples:
        box = rd.error_over_box(rm, spec, params, box_samples, progress=True)
        forces = [v for a, v in box["unknown_max_abs"].items() if a in model.static.pad_names]
        extra.update(box_samples=box_samples, box_failed=len(box["failed"]),
                     box_markers_max_pct_of_length=round(box["markers_max_pct_of_length"], 5),
                     box_force_max_pct_of_5N=round(100 * max(forces) / 5.0, 5) if forces else None)
    return _summary(f"{device} (reduced)", model, spec, params, results, wall, U_true, extra), rm


def _resample(x, n):
    """(frames, ...) sampled along the sequence -> (n, ...) by linear interpolation."""
    x = np.asarray(x, float)
    s, t = np.linspace(0, 1, len(x)), np.linspace(0, 1, n)
    flat = x.reshape(len(x), -1)
    if not flat.shape[1]:
        return np.zeros((n,) + x.shape[1:])
    return np.stack([np.interp(t, s, flat[:, j]) for j in range(flat.shape[1])], 1).reshape((n,) + x.shape[1:])


def _peak_rss_mb(f):
    """(f(), peak resident set size of the process during f [MB]): the kernel's high-water
    mark reset before the call (/proc/self/clear_refs), else getrusage's lifetime peak."""
    import resource
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        out = f()
        with open("/proc/self/status") as fh:
            hwm = next(int(line.split()[1]) for line in fh if line.startswith("VmHWM"))
        return out, hwm / 1024
    except OSError:
        out = f()
        return out, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _batch_row(device, model, rm, spec, params, targets, known, markers_true, force_true, force_col, n, chunk,
               n_check=20):
    """The batched reduced chain (`fem_jax.batch`) on the sequence resampled to n frames:
    forward frames/s after compile, compile time, peak RSS, value and gradient of a
    mean-squared marker (+ force) loss w.r.t. log E, log s and the n target vectors; errors
    against the full estimator (cold start, Clarabel) on n_check spread frames."""
    from fem_jax import batch as bt
    chunk = bt.DEFAULT_CHUNK if chunk is None else chunk
    T = jnp.asarray(_resample(targets, n))
    Kn = jnp.asarray(_resample(known, n).reshape(n, -1))
    M = jnp.asarray(_resample(markers_true, n))
    Fr = None if force_true is None else jnp.asarray(_resample(force_true, n))
    length = float(np.ptp(np.asarray(model.nodes)[:, 0]))
    fwd = lambda: jax.block_until_ready(bt.estimate_batch(rm, spec, params, T, Kn, chunk=chunk))
    t = time.perf_counter()
    fwd()
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    res, rss = _peak_rss_mb(fwd)
    fwd_s = time.perf_counter() - t

    def loss(theta, targets):
        p = params._replace(E=params.E * jnp.exp(theta[0]), scale=params.scale * jnp.exp(theta[1]))
        lam, markers, r = bt.differentiable_estimate_batch(rm, spec, p, targets, Kn, chunk=chunk)
        ok = r.status == inv.CONVERGED
        term = jnp.sum((markers - M) ** 2, axis=(1, 2)) / length ** 2
        if Fr is not None:
            term = term + (lam[:, force_col] - Fr) ** 2 / 5.0 ** 2
        return jnp.sum(jnp.where(ok, term, 0.0)) / jnp.maximum(jnp.sum(ok), 1)

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    theta = jnp.zeros(2)
    t = time.perf_counter()
    jax.block_until_ready(vg(theta, T))
    grad_compile_s = time.perf_counter() - t
    t = time.perf_counter()
    (val, (g_theta, g_t)), grad_rss = _peak_rss_mb(lambda: jax.block_until_ready(vg(theta, T)))
    grad_s = time.perf_counter() - t
    status = np.asarray(res.status)
    # against the full model's estimator on spread frames (its own cold start)
    idx = np.unique(np.linspace(0, n - 1, n_check).round().astype(int))
    full_spec = dataclasses.replace(spec, qp="clarabel")
    mk_err, f_err = [], []
    for k in tqdm(idx, desc="batch vs full", unit="frame", file=sys.stderr):
        est = inv.estimate(model, full_spec, params, np.asarray(T[k]), np.asarray(Kn[k]))
        if int(est.status) != inv.CONVERGED or int(status[k]) != inv.CONVERGED:
            continue
        mk_err.append(float(np.linalg.norm(np.asarray(est.markers) - np.asarray(res.markers[k]), axis=1).max()))
        if force_col is not None:
            f_err.append(abs(float(est.lam[force_col]) - float(res.lam[k, force_col])))
    row = dict(device=f"{device} (reduced, batched)", batch_frames=n, batch_chunk=chunk, jax_devices=len(jax.devices()),
               batch_fps=round(n / fwd_s, 1), batch_forward_s=round(fwd_s, 3), batch_compile_s=round(compile_s, 1),
               batch_peak_rss_mb=round(rss, 1), batch_grad_s=round(grad_s, 3),
               batch_grad_compile_s=round(grad_compile_s, 1), batch_grad_peak_rss_mb=round(grad_rss, 1),
               batch_grad_over_forward=round(grad_s / fwd_s, 2),
               batch_gn_iters_mean=round(float(np.mean(np.asarray(res.iterations))), 2),
               batch_gn_iters_max=int(np.max(np.asarray(res.iterations))),
               status_counts={inv.STATUS_NAMES[int(c)]: int((status == c).sum()) for c in np.unique(status)},
               loss=float(val), grad_log_E=float(g_theta[0]), grad_log_scale=float(g_theta[1]),
               grad_targets_finite=bool(np.all(np.isfinite(np.asarray(g_t)))),
               vs_full_frames=len(mk_err),
               vs_full_markers_max_pct_of_length=round(100 * max(mk_err, default=np.nan) / length, 5),
               vs_full_markers_mean_pct_of_length=round(100 * float(np.mean(mk_err)) / length, 5) if mk_err else None,
               n_predictors=int(rm.snap_q.shape[0]))
    if force_col is not None:
        row.update(vs_full_force_max_pct_of_5N=round(100 * max(f_err, default=np.nan) / 5.0, 5),
                   vs_full_force_mean_pct_of_5N=round(100 * float(np.mean(f_err)) / 5.0, 5) if f_err else None)
    return row


def bench_finger(frames, qp, reduced_qp=None, batch_frames=1000, chunk=None, device="finger", box_samples=0):
    dev = dv.load(device)
    model = dv.device_model(dev)
    p = dv.device_params(model, dev)
    pad = dv.nominal_pad(dev)
    spec = dv.device_spec(model, dev, p, pads=pad, qp=qp)
    s = np.linspace(0, 1, frames)
    pressure = dev.nominal["pressure"] * (1.5 / 1.8) * np.minimum(1.0, 3 * s)
    force = 5.0 * np.clip(np.sin(np.pi * (s - 0.3) / 0.6), 0, None) * (s > 0.3) * (s < 0.9)
    j = model.static.pad_names.index(pad)
    truth = lambda k: p._replace(pressure=jnp.asarray(pressure[k]), forces=p.forces.at[j].set(force[k]))
    U_true = _truth_sequence(model, truth, frames)
    targets = [np.asarray(inv.readout(model, spec, U)) for U in U_true]
    known = pressure[:, None]
    results, wall = _timed_sequence(model, spec, p, targets, known)
    f_est = np.array([float(r.lam[1]) for r in results])
    row = _summary(dev.id, model, spec, p, results, wall, U_true,
                   dict(force_error_pct=round(100 * float(np.mean(np.abs(f_est - force))) / 5.0, 5)))
    row["profile"] = _profile(model, spec, truth(frames // 2), results[frames // 2].u)
    rows = [row]
    if reduced_qp:
        def force_err(res):
            f = np.array([float(r.lam[1]) for r in res])
            return dict(force_error_pct=round(100 * float(np.mean(np.abs(f - force))) / 5.0, 5),
                        force_vs_full_estimate_pct=round(100 * float(np.max(np.abs(f - f_est))) / 5.0, 5))

        rspec = dataclasses.replace(spec, qp=reduced_qp)
        row, rm = _reduced_row(dev.id, model, rspec, p, targets, known, U_true, results,
                               dv.reduced_training(dev), force_err, box_samples)
        rows.append(row)
        if batch_frames:
            markers = np.array([np.asarray(fj.effector_positions(model, U, "markers")) for U in U_true])
            rows.append(_batch_row(dev.id, model, rm, rspec, p, targets, known, markers, force, 1, batch_frames, chunk))
    return rows


def bench_strip(frames, qp, reduced_qp=None, batch_frames=1000, chunk=None, device="strip", box_samples=0):
    dev, g = dv.load(device), pm.StripGeometry()
    extra = (Pad("t50mm", (0.050, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius),
             Pad("t100mm", (0.100, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius))
    model = fj.build_model(dv.device_mesh(dev), dev.material.law, pads=dev.pads + extra)
    p = dv.device_params(model, dev)
    spec = dv.device_spec(model, dev, p, qp=qp)  # the well-posed five of the paper's six pads
    six = dv.device_spec(model, dev, p, pads=dev.pad_names, qp=qp)
    _, W6, _ = inv.effector_response_jit(model, six, p, jnp.zeros(model.static.n_free))
    s = np.linspace(0, 2 * np.pi, frames)
    f_max = 0.5 * pm.strip_nominal_force()
    a = f_max * np.sin(s)
    b = -0.6 * f_max * np.sin(2 * s + 0.5)
    i, k = model.static.pad_names.index("t50mm"), model.static.pad_names.index("t100mm")
    truth = lambda n: p._replace(forces=p.forces.at[i].set(a[n]).at[k].set(b[n]))
    U_true = _truth_sequence(model, truth, frames)
    targets = [np.asarray(inv.readout(model, spec, U)) for U in U_true]
    results, wall = _timed_sequence(model, spec, p, targets, np.zeros((frames, 0)))
    sensed = np.mean([float(np.linalg.norm(np.asarray(r.effector_residual))) for r in results])
    row = _summary("strip", model, spec, p, results, wall, U_true,
                   dict(sensed_angle_residual_rad=sensed, actuators=list(spec.actuators),
                        w_condition_six_pads_at_rest=float(np.linalg.cond(np.asarray(W6)))))
    row["profile"] = _profile(model, spec, truth(frames // 4), results[frames // 4].u)
    rows = [row]
    if reduced_qp:
        rspec = dataclasses.replace(spec, qp=reduced_qp)
        row, rm = _reduced_row("strip", model, rspec, p, targets, np.zeros((frames, 0)), U_true, results,
                               dv.reduced_training(dev), None, box_samples)
        rows.append(row)
        if batch_frames:
            markers = np.array([np.asarray(fj.effector_positions(model, U, "markers")) for U in U_true])
            rows.append(_batch_row("strip", model, rm, rspec, p, targets, np.zeros((frames, 0)), markers, None, None,
                                   batch_frames, chunk))
    return rows


def bench_chain_box(device: str, samples: int, cache: Path | None = None) -> list[dict]:
    """The calibration chain's reduced models (`calibration.chain.reduced_chain` at the device
    file's material: one basis for every contact point) against the full model over the
    estimator's box, per contact point (`reduced.error_over_box`, off the training samples)."""
    from calibration import chain as ch
    from fem_jax import reduced as rd

    est = ch.make_estimator(device)
    mp = ch.model_params(est.device.material.E)
    # not the shipped chain: train_s is then the training's (or the read of --chain-cache)
    red = ch.reduced_chain(est, mp, progress=True, cache=cache, use_shipped=False)
    params = canonical_params(ch.fem_params(est, mp))
    rows = []
    for x, (rm, spec) in red.problems.items():
        box = rd.error_over_box(rm, spec, params, samples, progress=True,
                                full_model=est.model_for(x) if est.moving_contact else None)
        row = dict(device=est.device.id, solver="reduced chain (calibration)", contact_x_m=x,
                   modes=int(rm.V.shape[1]), quadrature_points=int(rm.gp_w.shape[0]),
                   train_s=round(red.train_s, 1), box_samples=samples, box_failed=box["failed"],
                   box_markers_max_pct_of_length=box["markers_max_pct_of_length"])
        if est.moving_contact:
            row["box_force_max_pct_of_5N"] = 100 * box["unknown_max_abs"][spec.actuators[est.n_known]] / 5.0
        rows.append(row)
    return rows


# each shipped device's benchmark: its own synthetic load sequence (bench_strip, bench_finger)
SCENARIOS = {"strip": bench_strip, "finger": bench_finger}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--qp", default="clarabel", choices=inv.QP_BACKENDS)
    ap.add_argument("--devices", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    ap.add_argument("--reduced-qp", default="jax", choices=inv.QP_BACKENDS,
                    help="QP backend of the reduced-model rows (Clarabel's host round trip is ~2 ms)")
    ap.add_argument("--no-reduced", action="store_true", help="skip the reduced-model rows")
    ap.add_argument("--batch-frames", type=int, default=1000,
                    help="frames of the batched reduced chain's row (the sequence resampled; 0: no batch row)")
    ap.add_argument("--chunk", type=int, default=None,
                    help="frames vmapped together in the batched chain (default fem_jax.batch.DEFAULT_CHUNK)")
    ap.add_argument("--finger-device", default="finger",
                    help="the finger scenario's device: shipped id (finger, finger_bellows) or a device file")
    ap.add_argument("--box-samples", type=int, default=16,
                    help="actuation samples of the reduced model's error over the estimator's box (0: none)")
    ap.add_argument("--chain-box-samples", type=int, default=0,
                    help="also the calibration chain's reduced models' error over the box, per contact point, at "
                         "this many samples each (0: not measured)")
    ap.add_argument("--chain-cache", type=Path, default=None, help="the chain's reduced models are kept here")
    a = ap.parse_args(argv)
    if a.chain_box_samples:
        for device in a.devices:
            for row in bench_chain_box(a.finger_device if device == "finger" else "strip", a.chain_box_samples,
                                       a.chain_cache):
                print(json.dumps(row), flush=True)
        return 0
    for device in a.devices:
        rows = SCENARIOS[device](a.frames, a.qp, None if a.no_reduced else a.reduced_qp, a.batch_frames, a.chunk,
                                 a.finger_device if device == "finger" else "strip", a.box_samples)
        for row in rows:
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    sys.exit(main())
