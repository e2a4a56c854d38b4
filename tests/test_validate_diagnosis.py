"""The blind validation's extra recordings: the plan is what the issue asks for, fixed in code."""
import pytest

from experiments import validate_diagnosis as vd
from experiments.lab import config as lc


def test_magnified_scales_magnitudes_and_keeps_time_constants():
    got = vd.magnified({"relax_amplitude": 0.04, "relax_tau_s": 3.0, "k_strip": 0.25, "scale": 1.08,
                      "prony": [[0.15, 1.0], [0.1, 20.0]], "camera_s": -0.05}, 2)
    assert got["relax_amplitude"] == pytest.approx(0.08)
    assert got["relax_tau_s"] == 3.0
    assert got["k_strip"] == pytest.approx(0.125)  # twice the compliance
    assert got["scale"] == pytest.approx(1.16)
    assert got["prony"] == [[0.3, 1.0], [0.2, 20.0]]
    assert got["camera_s"] == pytest.approx(-0.1)
    assert vd.magnified({"k_strip": 0.25, "scale": 1.08}, 4) == pytest.approx({"k_strip": 0.0625, "scale": 1.32})


@pytest.mark.parametrize("rig", ["strip", "finger"])
def test_extra_plan_covers_seeds_doubled_effects_a_pair_and_a_long_drift(rig):
    plan = dict(vd.extra_plan(rig))
    assert len(plan) == len(vd.extra_plan(rig))  # names unique
    nones = [c for c in plan.values() if not c.effects]
    assert sorted(c.seed for c in nones) == list(vd.LAB_SEEDS) and 0 not in vd.LAB_SEEDS  # seed 0 is the bundle's
    for e in lc.APPLIES[rig]:
        for k in (2, 4):
            c = plan[f"{rig}_{e}_x{k}"]
            assert list(c.effects) == [e] and c.seed == 0
            assert c.effects[e] == vd.magnified(lc.REALISTIC[e], k) != lc.REALISTIC[e]
    assert sorted(plan[f"{rig}_pair_x2"].effects) == sorted(vd.PAIRS[rig])
    drift = plan[f"{rig}_sensor_drift_5min"]
    assert list(drift.effects) == ["sensor_drift"] and sum(drift.sessions.values()) >= 300.0
    # instrument-only recordings come first (they reuse the no-effect solves within one process)
    mech = [any(e in lc.MECHANICAL for e in c.effects) for c in plan.values()]
    assert mech == sorted(mech)
