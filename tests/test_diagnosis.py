"""The gap diagnosis (calibration/diagnosis.py): extensions at zero are the base chain, the score's
gradient is the loss' gradient (central differences, float64), a blind strip case, no truth file."""
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibration import chain as ch
from calibration import diagnosis as dg
from calibration import identify as idf
from conftest import file_access, tight_chain

DATA = Path(__file__).resolve().parents[1] / "datasets"


@pytest.fixture(scope="module")
def strip_chain_cache(tmp_path_factory):
    """One cache of the strip's reduced chain for the blind runs (as a user's --cache: the strip's
    E and scale are not identified, so both runs train the same chain)."""
    return tmp_path_factory.mktemp("strip_chain")


@pytest.fixture(scope="module")
def blind_marker_offsets(tmp_path_factory, strip_chain_cache):
    """The diagnosis, run as a user runs it on a dataset (experiments.diagnose), on the recording
    with realistic marker offsets (0.3 mm rms, withheld from it), its file opens watched: (the
    diagnosis.json dict, the files opened, the output directory, its Context)."""
    from experiments import diagnose

    out = tmp_path_factory.mktemp("blind_marker_offsets")
    with file_access() as events:
        # discretisation left out: the refined mesh's chain trains for minutes (tested below on a coarser one)
        doc, ctx = diagnose.run(DATA / "strip_marker_offsets", out, progress=False, cache=strip_chain_cache,
                                discretisation=False)
    return doc, list(events), out, ctx


@pytest.fixture(scope="module")
def strip_ctx(blind_marker_offsets):
    """The staged strip calibration of the marker-offset recording with its reduced chain (the
    blind run's: calibrating it again would cost as much as the run)."""
    *_, ctx = blind_marker_offsets
    data = idf.prepare(DATA / "strip_marker_offsets")
    mp = ch.ModelParams(*ctx.nuisance0)
    return data, ctx.est, ctx.red, ctx.reg, mp, ctx


def test_every_extension_at_zero_is_the_base_chain(strip_ctx):
    data, est, red, reg, mp, ctx = strip_ctx
    s = ctx.sessions["val"]
    phi0 = jnp.zeros(ctx.lay.size)
    # readings and targets are the calibration's own
    R = np.asarray(dg.readings(ctx.lay, phi0, s, ctx.spread))
    np.testing.assert_allclose(R, data.frames["val"].resistance, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(dg.targets(ctx, phi0, "val")), idf.regressor_targets(reg, data, "val"),
                               rtol=0, atol=1e-10)
    # the chain with every candidate in the layout at zero equals the chain without candidates
    bare = dg.make_context(est, red, reg, mp, data, cands=())
    ev_all = dg.evaluate(ctx, phi0, ctx.nuisance0, "val", jacobian=False)
    ev_bare = dg.evaluate(bare, jnp.zeros(0), bare.nuisance0, "val", jacobian=False)
    assert ev_all.ok.sum() > 0.95 * len(ev_all.ok)
    np.testing.assert_array_equal(ev_all.ok, ev_bare.ok)
    np.testing.assert_allclose(ev_all.r, ev_bare.r, rtol=0, atol=1e-9)
    # and the chain's markers are those of the batched reduced estimator on the same targets
    _, markers, status = ch.estimate_frames_reduced(est, red, mp, idf.regressor_targets(reg, data, "val"), None, None)
    ok = status == 0
    np.testing.assert_allclose(ev_all.r[ok], ((markers - data.frames["val"].markers[s.rows]).reshape(len(ok), -1)
                                              / idf.MARKER_SCALE)[ok], atol=1e-9)
    # one candidate switched on moves the residual (the test above is not vacuous)
    phi = phi0.at[ctx.lay.slices["marker_offsets"].start].set(1e-4)
    assert np.abs(dg.evaluate(ctx, phi, ctx.nuisance0, "val", jacobian=False).r - ev_all.r).max() > 0.05


def _thinned(ctx, every=4):
    """ctx on every `every`-th frame of the fit session: the checks below compare sums over its
    frames, which fewer frames check as well (the sensor model still runs on the whole stream,
    so hysteresis and drift keep their history)."""
    val = ctx.sessions["val"]
    return dataclasses.replace(ctx, sessions={**ctx.sessions, "val": val._replace(rows=val.rows[::every])})


def _tight(ctx):
    """ctx with its chains' estimates converged far below the differences' steps (the default
    stops the Gauss-Newton at 1e-6: its noise alone is ~1e-3 of these differences)."""
    return dataclasses.replace(ctx, red=tight_chain(ctx.red), alts={k: (e, tight_chain(r)) for k, (e, r) in ctx.alts.items()})


def _gradient_check(ctx, point, directions, rtol):
    """u . e (u = sum J^T r at point) against the central difference of 1/2 sum |r|^2 along each
    direction e, on the frames estimated at the point and at both ends; returns the evaluation at
    the point."""
    ev = dg.evaluate(ctx, point, ctx.nuisance0, "val")
    for e in directions:
        plus, minus = (dg.evaluate(ctx, point + sg * e, ctx.nuisance0, "val", jacobian=False) for sg in (1, -1))
        m = ev.ok & plus.ok & minus.ok
        assert m.sum() > 0.9 * len(m)   # (at 2 deg of tilt every strip frame failed before the settled predictors)
        u = np.einsum("ndp,nd->p", ev.J[m], ev.r[m])
        fd = 0.25 * (np.sum(plus.r[m] ** 2) - np.sum(minus.r[m] ** 2))
        assert abs(float(u @ e) - fd) <= rtol * abs(fd), (u @ e, fd, np.flatnonzero(e))
    return ev


# The steps, from sweeps of each parameter's step (CHANGELOG). Every parameter that reaches the
# readings goes through the plays and the strip CNN's ReLUs (2,304 per frame, ~4e6 over the
# training session the output layer's profile is refitted on): the loss is piecewise smooth, kinks
# ~1e-7 apart (relative), so a difference over 1e-4 of a parameter crosses some and is off by ~2e-3
# while one over 1e-5 crosses none and agrees to <= 6e-6. The time offset is worse: its loss slope
# is a small sum of large per-frame terms of both signs, and at 4 ms its kinks lie ~1e-8 s apart. Its
# difference is off by 9e-5 at 1e-8 s (the estimates' convergence noise), 4.5e-4 at 4e-8 s, 6e-3 at
# 1e-6 s and 0.2 at 1.6e-5 s; so it is checked where it enters, on the readings, to 2e-6 (3.5e-7
# measured), and through the whole chain to TIME_OFFSET_RTOL. The tilt is smooth, but the loss
# moves little with it: below 3e-2 of it the convergence noise dominates (1e-2: 4e-5 off, 3e-2:
# 6e-6, 1e-1: 3e-7).
READING_STEP, TILT_STEP = 1e-5, 1e-1
TIME_OFFSET_RTOL = 2e-3
GRADIENT_RTOL = 1e-5


def test_score_gradient_matches_central_differences(strip_ctx):
    """u = sum J^T r is the gradient of 1/2 sum |r|^2 in every kind of parameter: through the
    sensor model, the regressor's refitted output layer, the reduced estimator's implicit
    derivative, the gravity load and the camera's offsets. And a fit's Jacobian over its free
    columns alone is those columns of the full one: fewer columns than the targets' components
    (the chain's tangents the targets' own derivatives), more (each component's, composed), with
    the stiffening's column (its terms kept for it alone) and without."""
    *_, ctx = strip_ctx
    sl = ctx.lay.slices
    phi = np.zeros(ctx.lay.size)
    point = {"sensor_hysteresis": [0.0, 0.02, 0.0, 0.0, 0.0], "sensor_drift": [0.01, 0.002], "sensor_coupling": [0.01],
             "time_offset": [0.004], "gravity": [2.0]}   # stiffening: tests/test_diagnosis_finger.py
    for name, v in point.items():
        phi[sl[name]] = v
    phi[sl["marker_offsets"]] = 2e-5 * np.cos(np.arange(sl["marker_offsets"].stop - sl["marker_offsets"].start))
    cols = [sl["sensor_drift"].start, sl["sensor_drift"].start + 1,
            sl["sensor_coupling"].start, sl["marker_offsets"].start + 3]
    # central differences along each column at its own step (moved together, the sensor's steps
    # add up in the readings and cross a kink of the play: 1.1e-5 measured along a random mix)
    ctx = _tight(_thinned(ctx))
    directions = []
    for c in cols:
        e = np.zeros_like(phi)
        e[c] = READING_STEP * max(abs(phi[c]), 1e-3)
        directions.append(e)
    plays = np.zeros_like(phi)   # the hysteresis' weights together
    plays[sl["sensor_hysteresis"]] = READING_STEP * 0.02 * np.arange(1, 6)
    tilt = np.zeros_like(phi)
    tilt[sl["gravity"].start] = TILT_STEP * phi[sl["gravity"].start]
    delay = np.zeros_like(phi)
    delay[sl["time_offset"]] = READING_STEP * phi[sl["time_offset"]]
    # the time offset where it enters: both sessions' readings (the regressor's targets, and the
    # training session's features its output layer is refitted on), every frame
    for name in ("train", "val"):
        log_r = lambda p: jnp.log(dg.readings(ctx.lay, p, ctx.sessions[name], ctx.spread))
        jv = np.asarray(jax.jvp(log_r, (jnp.asarray(phi),), (jnp.asarray(delay),))[1])
        fd = 0.5 * np.asarray(log_r(jnp.asarray(phi + delay)) - log_r(jnp.asarray(phi - delay)))
        assert np.abs(jv - fd).max() <= 2e-6 * np.abs(fd).max(), (name, np.abs(jv - fd).max(), np.abs(fd).max())
    full = _gradient_check(ctx, phi, directions + [plays, tilt], GRADIENT_RTOL)
    _gradient_check(ctx, phi, [delay], TIME_OFFSET_RTOL)
    for cols in ([sl["time_offset"].start, sl["gravity"].start, sl["material_stiffening"].start],
                 np.arange(sl["marker_offsets"].start, sl["marker_offsets"].stop)):
        ev = dg.evaluate(ctx, phi, ctx.nuisance0, "val", columns=cols)
        # the targets come from another compiled program (the asked columns' forward mode): they,
        # and so the residuals, differ in rounding (2e-10 of the largest measured), the Jacobians
        # by up to 1.5e-10, the nuisance's directions by 5.3e-6 (with the stiffening's column) and
        # 4.6e-8 (without: a tangent without its zero-weighted terms)
        np.testing.assert_allclose(ev.r, full.r, rtol=0, atol=1e-9 * np.abs(full.r).max())
        np.testing.assert_allclose(ev.J, full.J[..., cols], rtol=0, atol=1e-8 * np.abs(full.J[..., cols]).max())
        np.testing.assert_allclose(ev.N, full.N, rtol=0, atol=1e-5 * np.abs(full.N).max())


def test_where_slices_partition_the_frames_and_coverage_marks_extrapolation(strip_ctx):
    """Every dimension of "where" puts each frame in exactly one slice; no training frame lies
    outside the training range, and readings far above it are all outside."""
    *_, ctx = strip_ctx
    for name in ("train", "test"):
        n = len(ctx.sessions[name].rows)
        for dim, groups in dg.slices(ctx, name).items():
            counts = sum(m.astype(int) for m in groups.values())
            assert counts.shape == (n,) and np.all(counts == 1), dim
    assert not dg.slices(ctx, "train")["coverage"]["outside training range"].any()
    test = ctx.sessions["test"]
    assert not dg.slices(ctx, "test")["coverage"]["outside training range"].all()
    hot = dataclasses.replace(ctx, sessions={**ctx.sessions, "test": test._replace(sensor_R=3.0 * test.sensor_R)})
    assert dg.slices(hot, "test")["coverage"]["outside training range"].all()


def test_mesh_blend_is_the_base_at_zero_and_its_gradient_is_exact(strip_ctx):
    """The discretisation candidate blends the outputs with a changed model's chain: at w = 0 the
    residuals are the base chain's exactly, and the score's gradient in w and, at w != 0, in
    the other parameters through both chains matches central differences. The changed model here
    is the strip on a *coarser* mesh (the blend does not care which way the mesh changes; the
    refined one, `refined_estimator`, takes minutes to train)."""
    data, est, red, reg, mp, ctx = strip_ctx
    coarse = ch.make_estimator(data.device, max_cell=(0.012, 0.01, 0.002), min_cell=None)
    assert coarse.model.static.n_free < est.model.static.n_free
    blend = dg.make_context(est, red, reg, mp, data, alts={"discretisation": (coarse, ch.reduced_chain(coarse, mp))})
    assert "discretisation" in {c.name for c in blend.lay.cands} and "discretisation" not in dg.untested(blend.lay)
    assert "discretisation" in dg.untested(ctx.lay)   # without a changed model it is untested, not absent
    assert dg.refined_estimator(est).model.static.n_free <= dg.REFINED_MAX_DOFS   # the strip's own: 6,600 DOFs
    sl = blend.lay.slices
    blend, ctx = _thinned(blend), _thinned(ctx)
    phi0 = np.zeros(blend.lay.size)
    ev_b, ev_0 = dg.evaluate(blend, phi0, blend.nuisance0, "val"), dg.evaluate(ctx, np.zeros(ctx.lay.size), ctx.nuisance0, "val")
    ok = ev_b.ok
    assert ok.sum() > 0.9 * len(ok) and not np.any(ok & ~ev_0.ok)
    np.testing.assert_array_equal(ev_b.r[ok], ev_0.r[ok])
    # the coarse chain's outputs differ: the w column is not zero
    w_col = sl["discretisation"].start
    assert np.abs(ev_b.J[ok][:, :, w_col]).max() > 1e-3
    # at w = 0 along w alone; at w = 0.3 with the sensor and the tilt on (their derivatives
    # through both chains), as the score test and the fits use them
    blend = _tight(blend)
    moved = np.zeros(blend.lay.size)
    moved[[w_col, sl["sensor_hysteresis"].start, sl["gravity"].start]] = [0.3, 0.02, 2.0]
    def along(cols, steps):
        e = np.zeros(blend.lay.size)
        e[cols] = steps
        return e
    _gradient_check(blend, phi0, [along([w_col], 1e-3)], GRADIENT_RTOL)
    hyst, tilt = sl["sensor_hysteresis"].start, sl["gravity"].start
    _gradient_check(blend, moved, [along([w_col, hyst], [1e-3, READING_STEP * 0.02]), along([tilt], TILT_STEP * 2.0)],
                    GRADIENT_RTOL)


def test_blind_strip_marker_offsets_no_wrong_cause_and_never_reads_truth(blind_marker_offsets):
    """The blind run on the marker-offset recording opens no truth file, and it names no other
    cause -- the offsets are present or not detectable at this noise level (the 20 s sessions
    give 10 blocks; README: what the bundled recordings allow)."""
    doc, events, out, _ = blind_marker_offsets
    assert not [e for e in events if "truth.json" in e[1]]
    assert any(p.endswith("sensor.npz") for _, p in events)
    assert {f["effect"] for f in doc["ranking"] if f["verdict"] == "present"} <= {"marker_offsets"}
    assert {f["effect"] for f in doc["ranking"]} == {c.name for c in dg.candidates(("sensor",), 11)}
    assert all(f["verdict"] in ("present", "not_detectable", "absent") for f in doc["ranking"])
    for name in ("diagnosis.json", "report.md", "diagnosis.png", "calibration.npz"):
        assert (out / name).exists()


def test_blind_strip_no_effect_names_nothing(tmp_path, strip_chain_cache):
    from experiments import diagnose

    doc, _ = diagnose.run(DATA / "strip_none", tmp_path / "out", progress=False, cache=strip_chain_cache,
                          discretisation=False)
    assert [f["effect"] for f in doc["ranking"] if f["verdict"] == "present"] == []
    assert doc["gap_final"] == doc["gap_base"]


def test_coverage_note_only_when_most_of_the_gap_is_extrapolation():
    """The report blames the training data's reach only when the frames outside its range hold
    more than COVERAGE_SHARE of the held-out gap, and says how much and on how many frames."""
    cell = lambda share, frames: {"share": share, "ci90": [share - 0.1, share + 0.05], "frames": frames,
                                  "excess": share / frames}
    where = lambda share, frames: {"coverage": {"inside training range": cell(1 - share, 1 - frames),
                                                "outside training range": cell(share, frames)}}
    note = dg.coverage_note(where(0.94, 0.16))
    assert note is not None and "94 %" in note and "16 %" in note
    assert dg.coverage_note(where(dg.COVERAGE_SHARE, 0.16)) is None
    assert dg.coverage_note(where(0.3, 0.02)) is None


def test_a_base_model_that_estimates_too_few_frames_is_not_diagnosed(monkeypatch):
    """A held-out split the calibrated model estimates under MIN_ESTIMATED of is refused with a
    NotEstimated error that names the session and the count (strip, 4x marker offsets: 0 of 597
    frames converged, and the screen ran on none), not ranked; at the minimum it goes on."""
    import types
    lay = types.SimpleNamespace(size=3)
    ctx = types.SimpleNamespace(lay=lay, nuisance0=np.zeros(2))
    n_ok = {"val": 10, "test": 3}

    def fake_evaluate(ctx, phi, nu, name, jacobian=True, use_camera_targets=False, **kw):
        ok = np.arange(10) < n_ok[name]
        r = np.ones((10, 4))
        return dg.Evaluation(r, np.zeros((10, 4, 3)) if jacobian else None, np.zeros((10, 4, 2)) if jacobian else None, ok)

    monkeypatch.setattr(dg, "evaluate", fake_evaluate)
    with pytest.raises(dg.NotEstimated, match=r"3 of 10 frames of session 'test'"):
        dg._base(ctx, "val", "test")
    n_ok["test"] = int(np.ceil(dg.MIN_ESTIMATED * 10))
    assert dg._base(ctx, "val", "test")[-1].ok.sum() == n_ok["test"]
    n_ok["val"] = 0
    with pytest.raises(dg.NotEstimated, match="session 'val'"):
        dg._base(ctx, "val", "test")


def test_score_test_sign_flip_null_is_calibrated():
    """On residuals that are pure block noise the screen's p-values are uniform (a 5 % test
    rejects ~5 %), and a real signal in the residual is found."""
    rng = np.random.default_rng(0)
    n, d = 600, 4
    t = np.arange(n) / 30.0
    rejections, found = 0, 0
    for k in range(200):
        block_noise = np.repeat(rng.normal(size=(n // 60 + 1, d)), 60, axis=0)[:n]
        J = rng.normal(size=(n, d, 1))
        r = block_noise * J[..., 0] + 0.1 * rng.normal(size=(n, d))  # score contributions symmetric per block
        ev = dg.Evaluation(r, J, np.zeros((n, d, 0)), np.ones(n, bool))
        rejections += dg.score_test(ev, [0], t, False, np.ones(n, bool)).p_value < 0.05
        ev_sig = dg.Evaluation(r - 1.0 * J[..., 0], J, np.zeros((n, d, 0)), np.ones(n, bool))
        found += dg.score_test(ev_sig, [0], t, True, np.ones(n, bool)).p_value < 0.05
    assert 0.01 <= rejections / 200 <= 0.10
    assert found / 200 > 0.95


def test_one_sided_screen_of_several_weights_is_calibrated_and_finds_one():
    """The screen of several non-negative parameters (the hysteresis' play weights) counts only
    scores that lower the loss. Null: residuals that are block noise, columns correlated with
    each other as neighbouring plays' are -- it rejects at about its level. An effect in one
    weight: found."""
    rng = np.random.default_rng(2)
    n, d, p = 600, 3, 4
    t = np.arange(n) / 30.0
    rejections, found = 0, 0
    for k in range(200):
        base = rng.normal(size=(n, d, 1))
        J = base + 0.5 * rng.normal(size=(n, d, p))        # correlated columns
        r = np.repeat(rng.normal(size=(n // 60 + 1, d)), 60, axis=0)[:n] * base[..., 0] + 0.1 * rng.normal(size=(n, d))
        ev = dg.Evaluation(r, J, np.zeros((n, d, 0)), np.ones(n, bool))
        rejections += dg.score_test(ev, list(range(p)), t, True, np.ones(n, bool), seed=k).p_value < 0.05
        ev_sig = dg.Evaluation(r - 1.0 * J[..., 2], J, np.zeros((n, d, 0)), np.ones(n, bool))
        found += dg.score_test(ev_sig, list(range(p)), t, True, np.ones(n, bool), seed=k).p_value < 0.05
    assert 0.01 <= rejections / 200 <= 0.09
    assert found / 200 > 0.9


def test_isolation_tells_an_effect_from_an_unrelated_rival_but_not_from_its_look_alike():
    """Block noise plus a weak effect in column A (the screen finds it): A is isolated from a
    rival whose signature is unrelated to A's, and mostly not from one that looks like A
    (correlation 0.95 frame by frame, as a sensor lag and a hysteresis do on a sinusoidal load):
    the data seldom say which of the two it is. A signature that is A's, scaled, is never
    isolated; a block's gain is its share of the one Gauss-Newton step's decrease."""
    rng = np.random.default_rng(3)
    n, d, rho = 600, 3, 0.95
    t, mask = np.arange(n) / 30.0, np.ones(n, bool)
    apart, told_from_look_alike, screened = 0, 0, 0
    for k in range(100):
        a = rng.normal(size=(n, d))
        look_alike = rho * a + np.sqrt(1 - rho ** 2) * rng.normal(size=(n, d))
        J = np.stack([a, rng.normal(size=(n, d)), look_alike, 2.0 * a], -1)
        noise = np.repeat(rng.normal(size=(n // 60 + 1, d)), 60, axis=0)[:n] * rng.normal(size=(n, d))
        ev = dg.Evaluation(noise - 0.15 * a, J, np.zeros((n, d, 0)), mask)
        g = [dg.block_gains(ev, [j], t, True, mask) for j in range(4)]
        np.testing.assert_allclose(g[0].sum(), max(-np.sum(a * ev.r), 0.0) ** 2 / np.sum(a * a), rtol=1e-9)
        assert dg.isolation_p(g[0], g[3]) == 1.0
        screened += dg.score_test(ev, [0], t, True, mask, seed=k).p_value < 0.05
        apart += dg.isolation_p(g[0], g[1], seed=k) < 0.05
        told_from_look_alike += dg.isolation_p(g[0], g[2], seed=k) < 0.05
    assert screened >= 95      # 100 measured
    assert apart >= 90         # 99
    assert told_from_look_alike <= 45   # 28


def test_a_fits_gains_are_its_one_step_gains_when_linear_and_more_when_not():
    """The isolation check compares fitted candidates by what their fits explain, block by
    block: for a residual linear in the parameter (and the nuisance), counted from the nuisance's
    own refit, that is the one Gauss-Newton step's gain exactly (nuisance projected out); for one
    whose effect is a shift (r = noise - sin(w (t + delta)) + sin(w t), a lag of 0.25 of a
    period) the linearised step at zero explains less than the fitted lag does."""
    rng = np.random.default_rng(5)
    n, d = 600, 2
    t, mask = np.arange(n) / 30.0, np.ones(n, bool)
    a, N = rng.normal(size=(n, d, 1)), rng.normal(size=(n, d, 2))
    r0 = rng.normal(size=(n, d)) - 0.3 * a[..., 0] + 0.5 * N[..., 0]
    ev = dg.Evaluation(r0, a, N, mask)
    # the fit over the parameter and the nuisance together; the gain is its part beyond the nuisance's own
    A = np.concatenate([a, N], -1).reshape(-1, 3)
    both = np.linalg.lstsq(A, -r0.reshape(-1), rcond=None)[0]
    nu_only = np.linalg.lstsq(N.reshape(-1, 2), -r0.reshape(-1), rcond=None)[0]
    at_nuisance = dg.Evaluation(r0 + N @ nu_only, a, N, mask)
    fitted = dg.Evaluation(r0 + np.einsum("ndp,p->nd", np.concatenate([a, N], -1), both), a, N, mask)
    one_step = dg.block_gains(ev, [0], t, False, mask).sum()
    np.testing.assert_allclose(dg.fitted_gains(at_nuisance, fitted, mask, t).sum(), one_step, rtol=1e-9)
    # counted from the model before the nuisance's refit, the nuisance's own gain would be credited to A
    assert dg.fitted_gains(ev, fitted, mask, t).sum() > 2 * one_step
    # a frame either model fails to estimate counts in no block
    lost = mask.copy()
    lost[:60] = False   # the first 2 s block
    g_lost = dg.fitted_gains(at_nuisance, dg.Evaluation(fitted.r, a, N, lost), mask, t)
    np.testing.assert_allclose(g_lost[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(g_lost[1:], dg.fitted_gains(at_nuisance, fitted, mask, t)[1:], rtol=1e-12)
    # a lag: nonlinear in delta
    w, delta = 2 * np.pi / 4.0, 1.0
    noise = 0.05 * rng.normal(size=(n, 1))
    shift = lambda dl: np.sin(w * (t + dl))[:, None]
    r_lag = noise - shift(delta) + shift(0.0)
    ev_lag = dg.Evaluation(r_lag, (w * np.cos(w * t))[:, None, None], np.zeros((n, 1, 0)), mask)
    fitted_lag = dg.Evaluation(r_lag + shift(delta) - shift(0.0), ev_lag.J, ev_lag.N, mask)
    one_step, fit = dg.block_gains(ev_lag, [0], t, False, mask).sum(), dg.fitted_gains(ev_lag, fitted_lag, mask, t).sum()
    assert fit > 1.5 * one_step > 0


def test_hysteresis_correction_undoes_a_prandtl_ishlinskii_reading():
    """A reading made by a Prandtl-Ishlinskii operator on the strain (plays at the candidate's
    thresholds, weights summing to 0.3) along loops of several amplitudes and periods of 4-6 s:
    the correction is linear in its weights, and at the least-squares weights it takes the
    reading to within a part of its lag of the strain (the operator's inverse is in the family,
    near enough); with the weights at zero it is the reading."""
    n, n_seg = 900, 2
    t = np.arange(n) / 30.0
    u = np.stack([0.05 * np.sin(2 * np.pi * t / 6.0) * (1 + 0.5 * np.sin(2 * np.pi * t / 17.0)),
                  0.03 * np.sin(2 * np.pi * t / 4.0 + 1.0)], 1)
    spread = u.std(0)
    w = np.array([0.05, 0.1, 0.1, 0.05, 0.0])
    thr = np.asarray(dg.HYSTERESIS_THRESHOLDS)[:, None] * spread
    plays = np.stack([np.asarray(dg._play(jnp.asarray(u), jnp.asarray(r))) for r in thr], 1)   # (n, G, n_seg)
    x = u - np.einsum("g,ngc->nc", w, u[:, None, :] - plays)
    lay = dg.layout([c for c in dg.candidates(("sensor",), 3) if c.name == "sensor_hysteresis"])
    empty = jnp.zeros(0)
    s = dg.Session(jnp.asarray(t), np.arange(n), jnp.asarray(t), jnp.asarray(np.exp(x)), jnp.zeros((n, 3, 2)),
                   empty, empty, empty, empty, np.zeros(n))
    correct = lambda a: np.log(np.asarray(dg.readings(lay, jnp.asarray(a, float), s, jnp.asarray(spread))))
    np.testing.assert_array_equal(np.asarray(dg.readings(lay, jnp.zeros(5), s, jnp.asarray(spread))), np.exp(x))
    x = correct(np.zeros(5))
    cols = np.stack([correct(e) - x for e in np.eye(5)], -1).reshape(-1, 5)
    np.testing.assert_allclose(correct(w) - x, (cols @ w).reshape(x.shape), atol=1e-15)   # linear
    a = np.linalg.lstsq(cols, (u - x).reshape(-1), rcond=None)[0]
    lag, left = np.abs(x - u).max(0), np.abs(correct(a) - u).max(0)
    assert np.all(lag > 0.05 * spread)       # the loops are wide enough to matter
    assert np.all(left < 0.15 * lag), (left, lag, a)   # 0.11 and 0.06 of it


def test_nuisance_absorbs_what_it_explains():
    """An effect whose signature is the nuisance's (here a copy of the log E column) scores
    nothing once the nuisance is projected out."""
    rng = np.random.default_rng(1)
    n, d = 300, 3
    N = rng.normal(size=(n, d, 2))
    J = N[..., :1] * 2.0
    r = 0.3 * N[..., 0] + 0.01 * rng.normal(size=(n, d))
    ev = dg.Evaluation(r, J, N, np.ones(n, bool))
    sc = dg.score_test(ev, [0], np.arange(n) / 30.0, False, np.ones(n, bool))
    assert sc.p_value > 0.05
    assert abs(sc.u[0]) < 1e-8 * np.abs(np.einsum("ndp,nd->p", J, r)).max()


def test_finger_candidates_cover_its_streams():
    finger = idf.prepare(DATA / "finger_none")
    streams = set().union(*(rec.streams for rec in finger.recordings.values()))
    cands = {c.name: c for c in dg.candidates(tuple(streams), 11)}
    assert cands["time_offset"].params == ("sensor_s", "pressure_s", "force_s")
    # its force clock shows against the camera's shape: the mechanics path, where a force is recorded
    assert cands["time_offset"].mechanical
    assert not next(c for c in dg.candidates(("sensor", "camera"), 11) if c.name == "time_offset").mechanical
    assert "ft_bias_drift" in cands and "ft_bias_drift" not in {c.name for c in dg.candidates(("sensor", "camera"), 11)}
    assert not set(cands) & set(dg.UNTESTED)
    strip = {c.name for c in dg.candidates(("sensor", "camera"), 11)}
    assert "viscoelastic" in cands and "viscoelastic" not in strip      # only a recorded force shows it
    assert "viscoelastic" in dg.untested(dg.layout(dg.candidates(("sensor", "camera"), 11)))
    # discretisation is untested where no refined model is at hand (the bellows finger's would be
    # ~300,000 DOFs), not absent
    assert set(dg.untested(dg.layout(cands.values()))) == set(dg.UNTESTED) | {"discretisation"}
    assert dg.refined_estimator(ch.make_estimator(finger.device)) is None
    assert ch.make_estimator(finger.device).pad_x  # the finger's contact points exist for its chain


def test_viscoelastic_force_relaxes_like_a_prony_series():
    """Held at a constant shape after a step, the force of the Prony extension relaxes from
    F (1 + sum g_i) towards F with each term's time constant; zero weights give F itself."""
    lay = dg.layout([c for c in dg.candidates(("sensor", "force"), 1) if c.name == "viscoelastic"])
    t = jnp.arange(0.0, 30.0, 0.01)
    F = jnp.where(t >= 1.0, 2.0, 0.0)
    g = jnp.array([0.3, 0.1])
    out = np.asarray(dg.viscoelastic_force(lay, g, t, F))
    np.testing.assert_array_equal(np.asarray(dg.viscoelastic_force(lay, jnp.zeros(2), t, F)), np.asarray(F))
    after = np.asarray(t) - 1.0
    expect = 2.0 * (1.0 + sum(gi * np.exp(-after / tau) for gi, tau in zip(g, dg.VISCO_TAUS_S)))
    late = after > 0.2   # the discrete filter's first steps differ by O(dt / tau)
    np.testing.assert_allclose(out[late], expect[late], rtol=5e-3)
    # linear in F: columns of derivatives pass through it as the force does
    X = jnp.stack([F, 3.0 * F + 1.0], 1)
    np.testing.assert_allclose(np.asarray(dg.viscoelastic_force(lay, g, t, X))[:, 1],
                               np.asarray(dg.viscoelastic_force(lay, g, t, 3.0 * F + 1.0)), rtol=1e-12)


def test_contact_offset_keeps_the_base_moment():
    """A push delta further out than the pad needs the force F x / (x + delta) for the same base
    moment (at every contact point of the frames); no offset is F itself, and the force model
    passes derivative columns through as it passes the force."""
    lay = dg.layout([c for c in dg.candidates(("sensor", "force"), 1) if c.name in ("contact_location", "viscoelastic")])
    x = jnp.array([0.02, 0.02, 0.08, 0.08])
    F = jnp.array([1.0, 2.0, 1.0, 2.0])
    phi = jnp.zeros(lay.size).at[lay.slices["contact_location"]].set(0.002)
    out = np.asarray(dg.contact_force(lay, phi, x, F))
    np.testing.assert_allclose(out * (np.asarray(x) + 0.002), np.asarray(F * x), rtol=1e-12)
    assert out[0] / out[2] == pytest.approx((0.08 + 0.002) / 0.08 * 0.02 / (0.02 + 0.002))   # larger near the base
    np.testing.assert_array_equal(np.asarray(dg.contact_force(lay, jnp.zeros(lay.size), x, F)), np.asarray(F))
    # a frame without contact (NaN: a session without an arm) keeps its force, with a finite derivative
    free = x.at[1].set(jnp.nan)
    for p in (phi, jnp.zeros(lay.size)):
        out = np.asarray(dg.contact_force(lay, p, free, F))
        assert out[1] == 2.0 and np.all(np.isfinite(out))
        assert np.all(np.isfinite(np.asarray(jax.jacfwd(lambda q: dg.contact_force(lay, q, free, F))(p))))
    t = jnp.arange(4) * 0.1
    cols = np.asarray(dg.force_model(lay, phi, t, x, jnp.stack([F, 2 * F], 1)))
    np.testing.assert_allclose(cols[:, 1], 2 * np.asarray(dg.force_model(lay, phi, t, x, F)), rtol=1e-12)


def test_fit_steps_past_frames_it_may_lose_and_no_further():
    """A linear residual r = J (phi - 1) whose optimum phi = 1 leaves some frames unestimated
    (not ok beyond phi = 0.5): losing 1 of 100 the fit reaches the optimum, compared on the
    frames both points estimate; losing 10 (> MAX_LOST) it stops short of them."""
    n, d = 100, 2
    J = np.random.default_rng(1).normal(size=(n, d, 1))
    for lost, want in ((1, 1.0), (10, None)):
        def evaluate_fn(phi, nu, name, jacobian=True, columns=None, lost=lost):
            ok = np.ones(n, bool)
            ok[:lost] = phi[0] <= 0.5
            return dg.Evaluation(J[..., 0] * (phi[0] - 1.0), J if jacobian else None, np.zeros((n, d, 0)), ok)
        phi, _, ev = dg.fit(evaluate_fn, np.zeros(1), np.zeros(0), np.array([0]), np.array([], int), "val",
                            np.ones(n, bool), False)
        if want is None:
            assert 0.0 < phi[0] <= 0.5 and ev.ok.all()
        else:
            assert abs(phi[0] - want) < 1e-6 and ev.ok.sum() == n - lost
