"""No confident wrong answers from the equilibrium solver: non-physical parameters and float32
are refused up front, an unconverged result reads as one (status, residual at the full load),
and load stepping solves a large-deflection Neo-Hookean cantilever at least as cheaply as a hand
continuation."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from fem_jax.solver import Status, validate_params

# the large-deflection cantilever: 100 x 5 x 5 mm, TET10 20 x 1 x 1, E = 1 MPa, tip load
L, B, H, E = 0.1, 0.005, 0.005, 1e6
EI = E * B * H ** 3 / 12


def _cantilever(cells=(20, 1, 1), material="neo_hookean"):
    mesh = fj.box_mesh((L, B, H), cells, "TET10", "cantilever")
    mesh = fj.with_sets(mesh, node_sets={"clamped": np.flatnonzero(mesh.nodes[:, 0] < 1e-12)},
                        point_sets={"tip": [[L, B / 2, H / 2]]})
    pad = fj.Pad("end", (L, B / 2, H / 2), (1.0, 0.0, 0.0), radius=0.45 * min(B, H), direction=(0.0, 0.0, -1.0))
    return fj.build_model(mesh, material, pads=(pad,))


@pytest.fixture(scope="module")
def beam():
    return _cantilever()


def _load(model, alpha, nu=0.45, density=1100.0, **kw):
    """Params of a tip load P with P L^2 / EI = alpha."""
    return fj.make_params(model, E=E, nu=nu, density=density, forces=[alpha * EI / L ** 2], **kw)


@pytest.mark.parametrize("field, value, words", [
    ("E", -1e6, ["E = -1e+06 Pa", "Young's modulus"]),
    ("E", 0.0, ["E = 0 Pa", "positive"]),
    ("E", np.inf, ["E = inf Pa"]),
    ("scale", -1.0, ["scale = -1", "scale factor"]),
    ("nu", 0.5, ["nu = 0.5", "Poisson", "incompressible"]),
    ("nu", -1.0, ["nu = -1", "Poisson"]),
    ("forces", [np.nan], ["forces[0] = nan N", "finite"]),
    ("pressure", np.nan, ["pressure = nan Pa"]),
    ("gravity", [0.0, np.nan, 0.0], ["gravity[1] = nan m/s^2"]),
    ("density", -1.0, ["density = -1 kg/m^3"]),
])
def test_non_physical_parameters_are_refused(beam, field, value, words):
    # the fault guarded against: these were solved -- E < 0 converged with the tip moving
    # against the load; E = 0, nu = 0.5 and NaN loads came back converged=False, no reason
    p = _load(beam, 1.0)._replace(**{field: jnp.asarray(value, float)})
    for solve in (fj.equilibrium, fj.solve_full):
        with pytest.raises(ValueError) as err:
            solve(beam, p)
        for w in words:
            assert w in str(err.value), (str(err.value), w)


def test_validate_params_passes_physical_and_traced_params(beam):
    p = _load(beam, 1.0, scale=1.3, pressure=-2e3, gravity=(0.0, 0.0, -9.81))
    validate_params(fj.solver.canonical_params(p))
    validate_params(p._replace(nu=jnp.asarray(-0.99), density=jnp.asarray(0.0)))
    # inside jit the values are unknown: skipped, the solve's status speaks for it there
    assert float(jax.jit(lambda E: (validate_params(p._replace(E=E)), E)[1])(-1.0)) == -1.0


def test_bad_initial_state_is_refused(beam):
    p = _load(beam, 1.0)
    with pytest.raises(ValueError, match="shape"):
        fj.equilibrium(beam, p, u0=jnp.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        fj.equilibrium(beam, p, u0=jnp.full(beam.static.n_free, jnp.nan))


def test_non_finite_loads_inside_jit_give_bad_input(beam):
    # the traced path (no host check): a named status instead of a silent failure
    p = fj.solver.canonical_params(_load(beam, 1.0))
    u0 = jnp.zeros(beam.static.n_free)
    res = fj.solver._equilibrium_jit(beam, p._replace(forces=jnp.array([jnp.nan])), u0, fj.NewtonOptions())
    assert not bool(res.converged) and int(res.status) == Status.BAD_INPUT and int(res.iterations) == 0
    assert Status(int(res.status)).message.startswith("non-finite")


_FLOAT32_SCRIPT = """
import numpy as np, jax, fem_jax as fj
assert not jax.config.jax_enable_x64
mesh = fj.box_mesh((0.1, 0.01, 0.01), (5, 1, 1), "TET10", "c")
mesh = fj.with_sets(mesh, node_sets={"clamped": np.flatnonzero(mesh.nodes[:, 0] < 1e-12)})
pad = fj.Pad("end", (0.1, 0.005, 0.005), (1.0, 0.0, 0.0), radius=0.004, direction=(0.0, 0.0, -1.0))
model = fj.build_model(mesh, "linear", pads=(pad,))
try:
    res = fj.equilibrium(model, fj.make_params(model, E=1e6, nu=0.3, forces=[1e-3], density=1100.0))
    print("SOLVED converged", bool(res.converged), "residual", float(res.residual_norm))
except ValueError as err:
    print("REFUSED", err)
"""


def test_float32_is_refused():
    # the fault: with x64 off the solve ran in float32 and failed even this linear
    # cantilever (converged=False, residual inf, u = 0) without a word. conftest enables x64
    # in this process, so the check runs in a fresh interpreter
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, "-c", _FLOAT32_SCRIPT], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "REFUSED" in out.stdout and "jax_enable_x64" in out.stdout, out.stdout


def test_unconverged_result_reports_the_full_load_residual(beam):
    # the fault: residual_norm was that of the last *accepted* load increment (round-off
    # level at a load factor < 1), which reads converged
    p = _load(beam, 10.0)
    res = fj.equilibrium(beam, p, options=fj.NewtonOptions(max_iters=40))
    full = float(jnp.linalg.norm(fj.residual(beam, res.u, p)))
    f_ext = float(jnp.linalg.norm(fj.residual(beam, jnp.zeros_like(res.u), p)))
    assert np.isclose(float(res.residual_norm), full, rtol=1e-10)
    assert float(res.residual_norm) > 1e-3 * f_ext  # far from equilibrium at the requested load
    assert not bool(res.converged) and int(res.status) == Status.MAX_ITERATIONS
    assert 0.0 < float(res.load_factor) < 1.0 and int(res.increments) >= 1
    # converged: the same definition
    ok = fj.equilibrium(beam, _load(beam, 1.0))
    assert bool(ok.converged) and int(ok.status) == Status.CONVERGED
    assert np.isclose(float(ok.residual_norm), float(jnp.linalg.norm(fj.residual(beam, ok.u, _load(beam, 1.0)))),
                      rtol=1e-6, atol=1e-14)


@pytest.mark.parametrize("options, status", [
    (dict(max_increments=6), Status.MAX_INCREMENTS),
    (dict(min_load_step=0.1), Status.MIN_LOAD_STEP),
], ids=["max_increments", "min_load_step"])
def test_each_way_to_stop_has_its_status(beam, options, status):
    options = fj.NewtonOptions(**options)
    res = fj.equilibrium(beam, _load(beam, 10.0), options=options)
    assert not bool(res.converged) and int(res.status) == status and float(res.load_factor) < 1.0
    assert int(res.increments) + int(res.cutbacks) <= options.max_increments


def test_neo_hookean_large_deflection_beats_hand_continuation(beam):
    """P L^2 / EI = 10 at nu = 0.45 (the elastica's tip turns by about 80 degrees): the load
    stepping converges at the full load, in no more Newton iterations than 10 warm-started
    equal increments by hand, to the same equilibrium (the fault: it stopped part-way,
    converged=False)."""
    p = _load(beam, 10.0)
    res = fj.equilibrium(beam, p)
    assert bool(res.converged) and float(res.load_factor) == 1.0 and int(res.status) == Status.CONVERGED
    u, hand = None, 0
    for k in range(1, 11):
        step = fj.equilibrium(beam, _load(beam, 10.0 * k / 10), u0=u)
        assert bool(step.converged)
        u, hand = step.u, hand + int(step.iterations)
    assert int(res.iterations) <= hand, (int(res.iterations), hand)
    # the budget is per increment: more iterations in all than one increment may take
    opts = fj.NewtonOptions()
    assert int(res.increments) >= 2 and int(res.max_increment_iters) <= opts.max_step_iters < int(res.iterations)
    tip = lambda v: fj.effector_positions(beam, fj.full_displacement(beam, v), "tip")[0]
    assert float(jnp.linalg.norm(tip(res.u) - tip(u))) < 1e-6 * L
    assert float(tip(res.u)[2]) < H / 2 - 0.5 * L  # a large deflection along the load
