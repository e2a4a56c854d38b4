"""How far the estimator's own model is from the twin with every effect off (the inverse-crime check).

At the largest deformation of each rig's protocols, the twin (no effects) and the estimator's
model (fem_jax.devices, its own mesh and Neo-Hookean law) are given the same true loads and the
twin's true modulus; the difference of their tip markers, in % of the body length, is the
model-form gap that calibration cannot remove by fitting E (mesh, material law, contact pads,
constraint-layer stiffness, gravity across the width). With the estimator's default modulus the
gap also carries the modulus error (reported beside it).

    python -m experiments.lab.fidelity [BODY ...]   # one JSON object per body (default: every one)
"""
from __future__ import annotations

import json
import sys

import jax
import numpy as np

from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax.model import effector_positions, full_displacement
from fem_jax.solver import equilibrium

from . import protocols as pr
from . import twin as tw

# the protocols' largest loads (protocols.py) per body: strip, a push for 30 % tip deflection at
# the estimator's 98 mm point; a finger, the arm's largest push at its 80 mm point (5 N, or the
# box finger's moment cap) at the test pressure 1.2 kPa x the body's pressure scale
def _finger_largest(body: str) -> dict:
    g, max_moment = pr.FINGER_BODIES[body]
    return dict(x=0.080, pad="x80mm", force=min(pr.FINGER_MAX_FORCE, max_moment / 0.080),
                pressure=1.2e3 * g.pressure_scale)


LARGEST = {"strip": dict(x=pm.strip_pad_positions()[4], pad="f4", pressure=0.0),
           **{body: _finger_largest(body) for body in pr.FINGER_BODIES}}


def _strip_force(x, E):
    g = pm.StripGeometry()
    EI = E * g.width * g.thickness ** 3 / 12
    return 0.3 * g.length * 6 * EI / (x ** 2 * (3 * g.length - x))


def twin_vs_estimator(body: str, moduli: tuple = ("truth_E", "estimator_default_E")) -> dict:
    """The twin of `body` (a shipped device id, twin.BODIES) against the estimator's model of
    it at the body's largest protocol load (LARGEST), the estimator at each of `moduli`: the
    twin's true modulus ("truth_E") and the device file's ("estimator_default_E")."""
    rig = next(r for r, bodies in tw.BODIES.items() if body in bodies)
    truth = tw.TwinTruth(rig, **tw.TRUTH_DEFAULTS[rig], body=body)
    twin = tw.build_twin(truth)
    load = LARGEST[body]
    force = load.get("force") or _strip_force(load["x"], truth.E)
    # reached as the protocol reaches it: pressure first, then the force in steps
    ramp = np.concatenate([np.linspace(0, 1, 4), np.ones(6)])
    fr = np.concatenate([np.zeros(4), np.linspace(0, 1, 7)[1:]])
    hist = tw.solve_history(twin, load["pressure"] * ramp, (force * fr)[:, None] * tw.pad_shares(twin, [load["x"]]))
    tip_twin = tw.point_positions(twin, hist["U"][-1:].astype(float), twin.markers[-1:])[0, 0]

    dev = dv.load(body)
    model = dv.device_model(dev)
    names = model.static.pad_names
    f = np.zeros(len(names))
    f[names.index(load["pad"])] = force
    out = {"device": body, "twin_dofs": int(twin.model.static.n_free), "estimator_dofs": int(model.static.n_free),
           "load": {"x_m": float(load["x"]), "force_n": float(force), "pressure_pa": float(load["pressure"])},
           "tip_displacement_twin_m": float(np.linalg.norm(tip_twin - twin.markers[-1]))}
    length = float(np.max(np.asarray(model.nodes)[:, 0]))
    modulus = {"truth_E": truth.E, "estimator_default_E": dev.material.E}
    for label in moduli:
        E = modulus[label]
        p = dv.device_params(model, dev, E=E, pressure=load["pressure"], forces=f)
        r = equilibrium(model, p)
        if not bool(r.converged):
            raise RuntimeError(f"estimator {body}: the largest load did not converge")
        tip = np.asarray(effector_positions(model, full_displacement(model, r.u), "tip"))[0]
        out[f"tip_gap_m_{label}"] = float(np.linalg.norm(tip - tip_twin))
        out[f"tip_gap_pct_of_length_{label}"] = 100 * out[f"tip_gap_m_{label}"] / length
    return out


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    for body in sys.argv[1:] or [b for bodies in tw.BODIES.values() for b in bodies]:
        print(json.dumps(twin_vs_estimator(body)), flush=True)
