"""float64 for the solver and the gradient checks (DESIGN.md: at the entry points, not on import),
and one on-disk cache of compiled programs for the whole run."""
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
# Each module starts without the compiled programs of the ones before (`_fresh_jax_caches`), the
# test workers and the tests' own processes are separate, yet most compile the same strip and
# finger programs: they share them through JAX's persistent cache (keyed by the program, the
# versions and the flags, so a stale entry is never used). Set in the environment too, for the
# processes the tests start.
from fem_jax.files import keep_compiled_programs  # noqa: E402

keep_compiled_programs(pathlib.Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax_compiled")


import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

import pytest  # noqa: E402

from calibration import chain as ch  # noqa: E402
from fem_jax import devices as dv  # noqa: E402
from fem_jax import parametric as pm  # noqa: E402


# The files that take longest, longest first (CI of 2026-12-25: test_diagnosis ~1,100 s of test
# time, test_diagnosis_finger ~420 s, the rest ~130-330 s each). pytest-xdist's loadfile hands
# each worker the next file when it runs low; by default it takes them by number of tests, which
# left a 400 s file to start late on one worker while the other idled. Longest first keeps both
# cores busy to the end. A file not listed runs after these, in collection order.
LONGEST_FIRST = ("test_diagnosis.py", "test_diagnosis_finger.py", "test_identify.py", "test_batch.py", "test_lab.py",
                 "test_faults_inverse.py", "test_faults_identify.py", "test_reduced_box.py", "test_inverse.py",
                 "test_chain_reduced.py")


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):   # pytest-xdist: keep the order set below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable: a file's own order is kept


@pytest.fixture(scope="session")
def strip():
    return dv.device_model(dv.load("strip"), max_cell=(0.010, 0.005, 0.002), min_cell=None)  # coarse, uniform: test cost


def small_finger_device() -> dv.Device:
    """A short finger, coarse: same features (chamber, constraint layer, pads) at test cost,
    written as a device file into a fresh temporary directory (also by test processes of their
    own, which import this)."""
    g = pm.FingerGeometry(length=0.04, pad_positions=(0.02,), sensor_length=0.03, n_sensor_points=3)
    return dv.load(pm.write_finger_device(g, pathlib.Path(tempfile.mkdtemp()), "finger_small",
                                          max_cell=(0.012, 0.009, 0.0105)))


@pytest.fixture(scope="session")
def small_finger_dev():
    return small_finger_device()


@pytest.fixture(scope="session")
def small_finger(small_finger_dev):
    return dv.device_model(small_finger_dev)


def tight(spec, rtol: float = 1e-10):
    """spec converged far below a central difference's step (the estimator's default stops the
    Gauss-Newton at a 1e-6 relative step: its noise alone is ~1e-3 of such differences). The step
    budget rises with the tolerance: the small finger's worst frame converges linearly and needs
    15-17 Gauss-Newton steps to 1e-11 of the default 20, a margin rounding across runs has eaten."""
    return dataclasses.replace(spec, gn_rtol=rtol, max_gn_iters=60, newton=spec.newton._replace(rtol=rtol))


def tight_chain(red, rtol: float = 1e-10):
    """The reduced chain red (calibration.chain.ReducedChain) with every problem's spec `tight`."""
    return ch.ReducedChain({x: (rm, tight(spec, rtol)) for x, (rm, spec) in red.problems.items()}, red.train_s)


@pytest.fixture(autouse=True, scope="module")
def _fresh_jax_caches():
    """Each test module starts without the compiled programs of the ones before (the batched
    chain's are large): the suite's memory stays that of one module."""
    yield
    jax.clear_caches()


_WATCHERS: list[list] = []


def _audit(event, args):
    if _WATCHERS and event in ("open", "os.listdir", "os.scandir") and isinstance(args[0], (str, bytes, os.PathLike)):
        _WATCHERS[-1].append((event, os.fsdecode(args[0])))


@contextlib.contextmanager
def file_access():
    """The files opened and directories listed inside the block (PEP 578 audit events). An audit
    hook cannot be removed, so it is installed once, on first use, and idles outside the block."""
    if not hasattr(file_access, "installed"):
        sys.addaudithook(_audit)
        file_access.installed = True
    events = []
    _WATCHERS.append(events)
    try:
        yield events
    finally:
        _WATCHERS.pop()
