"""The diagnosis' mechanical candidates on a device with a force sensor (the small finger, its
recordings made by its own model): each at zero is the base chain, and the score's gradient is
the loss' gradient (central differences, float64) on both paths, through the stiffening's energy
term, the viscoelastic and contact-offset force models, the clamp's rotation and the force bias."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibration import chain as ch
from calibration import diagnosis as dg
from calibration import identify as idf
from calibration import regressors as rg
from calibration.frames import Frames, nominal_shape_vector
from conftest import tight_chain
from fem_jax.model import effector_positions, full_displacement, make_params
from fem_jax.solver import equilibrium

E_TRUE = 1.3e6
DT = 1.0 / 30.0


@pytest.fixture(scope="module")
def finger_ctx(small_finger_dev):
    """A 'train' pressure sweep and a 'val' arm session (pushes up and down at the one pad under
    pressure) of the small finger, with sensor, pressure and force streams on the camera clock,
    its regressor an untrained MLP, its reduced chain at E_TRUE."""
    dev = small_finger_dev
    est = ch.make_estimator(dev)
    model = est.model_for(est.pad_x[0])
    rng = np.random.default_rng(0)

    def session(pressures, forces):
        M = []
        for p, F in zip(pressures, forces):
            f = np.zeros(len(model.static.pad_names))
            f[0] = F
            par = make_params(model, E=E_TRUE, pressure=p, forces=f, nu=0.45, density=1100.0)
            U = full_displacement(model, equilibrium(model, par).u)
            M.append(np.asarray(effector_positions(model, U, "markers"))[:, (0, 2)])
        M = np.array(M) + 2e-5 * rng.normal(size=np.shape(M))   # camera noise
        return M, nominal_shape_vector(dev, M)

    n_tr, n_val = 10, 30
    p_tr = np.linspace(3e3, 12e3, n_tr)
    p_val = 8e3 + 1e3 * np.sin(np.arange(n_val) / 4.0)
    f_val = 1.0 + 0.8 * np.sin(np.arange(n_val) / 3.0)
    M_tr, Y_tr = session(p_tr, np.zeros(n_tr))
    M_val, Y_val = session(p_val, f_val)
    B = rng.normal(size=(8, Y_tr.shape[1]))   # the MLP reads 8 segments
    to_R = lambda y: 1e4 * np.exp(0.3 * np.tanh((y - Y_tr[0]) / 2e-3) @ B.T)  # noqa: E731
    frames, recs = {}, {}
    for name, M, Y, p, f in (("train", M_tr, Y_tr, p_tr, np.zeros(n_tr)), ("val", M_val, Y_val, p_val, f_val)):
        n = len(p)
        t = np.arange(n) * DT
        R = to_R(Y)
        frames[name] = Frames(t, R, M, p, f, np.zeros(n, int), (est.pad_x[0],))
        recs[name] = SimpleNamespace(streams={"sensor": {"t": t}, "pressure": {"t": t, "pressure_pa": p},
                                              "force": {"t": t, "force_n": f}}, resistance_ohm=R)
    data = idf.RigData(dev, frames, {"train": Y_tr, "val": Y_val}, {k: frames[k].resistance for k in frames},
                       {k: np.arange(len(frames[k].t)) for k in frames}, recs)
    reg = rg.init_finger_mlp(jax.random.PRNGKey(1), n_out=Y_tr.shape[1],
                             norm=rg.fit_normalisation(np.concatenate([data.X["train"], data.X["val"]]),
                                                       np.concatenate([Y_tr, Y_val])))
    mp = ch.model_params(E_TRUE, 1.0)
    red = ch.reduced_chain(est, mp)
    cands = [c for c in dg.candidates(("sensor", "pressure", "force"), M_tr.shape[1])
             if c.name in ("material_stiffening", "viscoelastic", "contact_location", "clamp_compliance",
                           "ft_bias_drift", "sensor_coupling")]
    return est, red, reg, mp, data, dg.make_context(est, red, reg, mp, data, cands=cands)


def test_mechanical_extensions_at_zero_are_the_base_chain(finger_ctx):
    est, red, reg, mp, data, ctx = finger_ctx
    bare = dg.make_context(est, red, reg, mp, data, cands=())
    for camera in (False, True):
        ev = dg.evaluate(ctx, jnp.zeros(ctx.lay.size), ctx.nuisance0, "val", jacobian=False, use_camera_targets=camera)
        ev0 = dg.evaluate(bare, jnp.zeros(0), bare.nuisance0, "val", jacobian=False, use_camera_targets=camera)
        assert ev.ok.all()
        np.testing.assert_allclose(ev.r, ev0.r, rtol=0, atol=1e-12)   # turning about the base by 0: an ulp
    assert {dg.path_of(ctx, c) for c in ctx.lay.cands if c.mechanical} == {dg.MECHANICS}
    assert dg.path_of(ctx, next(c for c in ctx.lay.cands if c.name == "sensor_coupling")) == dg.CHAIN


@pytest.mark.parametrize("camera", [True, False])
def test_mechanical_score_gradient_matches_central_differences(finger_ctx, camera):
    *_, ctx = finger_ctx
    sl = ctx.lay.slices
    phi = np.zeros(ctx.lay.size)
    point = {"material_stiffening": [0.8], "viscoelastic": [0.1, 0.05], "contact_location": [1e-3],
             "clamp_compliance": [0.02], "ft_bias_drift": [0.05, 0.1], "sensor_coupling": [0.01]}
    for name, v in point.items():
        phi[sl[name]] = v
    ev = dg.evaluate(ctx, phi, ctx.nuisance0, "val", use_camera_targets=camera)
    ok = ev.ok
    assert ok.sum() >= 8
    loss = lambda p, nu: 0.5 * np.sum(dg.evaluate(ctx, p, nu, "val", jacobian=False,  # noqa: E731
                                                  use_camera_targets=camera).r[ok] ** 2)
    u = np.einsum("ndp,nd->p", ev.J[ok], ev.r[ok])
    u_nu = np.einsum("ndp,nd->p", ev.N[ok], ev.r[ok])
    cols = [sl[n].start + k for n, v in point.items() for k in range(len(v))]
    rng = np.random.default_rng(0)
    for _ in range(2):
        e = np.zeros_like(phi)
        e[cols] = 1e-4 * np.abs(phi[cols]) * rng.choice([-1.0, 1.0], len(cols)) * rng.uniform(0.5, 1.5, len(cols))
        e_nu = 1e-5 * rng.choice([-1.0, 1.0], 2)
        fd = (loss(phi + e, ctx.nuisance0 + e_nu) - loss(phi - e, ctx.nuisance0 - e_nu)) / 2
        analytic = float(u @ e + u_nu @ e_nu)
        scale = float(np.abs(u[cols] * e[cols]).sum() + np.abs(u_nu * e_nu).sum())
        assert abs(analytic - fd) <= 1e-5 * max(abs(fd), 1e-3 * scale), (analytic, fd)
    # every candidate moves the loss (the check is not vacuous in any of them), the sensor's
    # coupling only through the sensor path
    moving = [sl[n].start for n in point if not (camera and n == "sensor_coupling")]
    assert np.all(np.abs(u[moving]) > 0)
    if camera:
        assert u[sl["sensor_coupling"].start] == 0.0


def test_time_offset_on_the_mechanics_path_sees_the_force_and_pressure_clocks_only(finger_ctx):
    """Where a force is recorded the time offset is screened on the mechanics path (the camera's
    shape as the target): there the force's and the pressure's offsets move the residual, with
    the loss' gradient in them (central differences), and the sensor's does not, so its
    parameter is left out of what a finding reports."""
    est, red, reg, mp, data, _ = finger_ctx
    to = next(c for c in dg.candidates(("sensor", "pressure", "force"), data.frames["train"].markers.shape[1])
              if c.name == "time_offset")
    # converged far below the differences' step: the pressure reaches the loss through the solves
    ctx = dg.make_context(est, tight_chain(red), reg, mp, data, cands=[to])
    assert dg.path_of(ctx, to) == dg.MECHANICS
    phi = np.array([0.0, 0.004, 0.01])   # off the streams' sample times: the interpolation is smooth there
    # the pressure's offset reaches the loss through the solves' known actuation (the free forces
    # follow it: fem_jax.batch.implicit_frame), the force's directly; on both paths
    for camera in (True, False):
        ev = dg.evaluate(ctx, phi, ctx.nuisance0, "val", use_camera_targets=camera)
        if camera:
            ok = ev.ok
            seen = dg._seen(ev.J, ok)
            assert seen.tolist() == [False, True, True]
            assert list(dg._param_report(to, phi, np.eye(3) * 1e-6, seen)) == ["pressure_s", "force_s"]
        m = ok & ev.ok
        u = np.einsum("ndp,nd->p", ev.J[m], ev.r[m])
        loss = lambda p: 0.5 * np.sum(dg.evaluate(ctx, p, ctx.nuisance0, "val", jacobian=False,  # noqa: E731
                                                  use_camera_targets=camera).r[m] ** 2)
        for k in (1, 2):
            e = np.zeros(3)
            e[k] = 1e-6
            fd = (loss(phi + e) - loss(phi - e)) / 2
            assert abs(u[k] * e[k] - fd) <= 1e-5 * abs(fd), (camera, k, u[k] * e[k], fd)
