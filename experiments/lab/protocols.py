"""Load histories of the recording protocols of DESIGN.md (what the hand, the arm and the pump do).

Every history is smooth in time (sin^2 envelopes, raised-cosine ramps), so the quasi-static
twin can be solved at keyframes and its outputs interpolated in time (recorder.py). A session
is a `LoadHistory` on a uniform fine grid; loads are point loads at positions x along the body
(the twin spreads each over its contact pads).

- strip, all sessions: hand-like pushes, 1-3 at a time, at random points (never within 3 mm of
  the estimator's six actuator points), from either side, peaks sized by a linear beam estimate
  to tip deflections of 5-30 % of the length; forces are not recorded.
- finger "sweep": pressure 0 -> 2 kPa x the body's pressure scale -> 0 by raised cosines, no contact.
- finger "train": slowly varying pressure (0.8-1.8 kPa x scale) with hand pushes at random
  points; neither points nor forces recorded.
- finger "val" / "test": pressure held at 1.5 / 1.2 kPa (x scale); the arm at each known point
  in turn: approach (1 s), normal force ramped up to a peak (3 s) and down (3 s), retract (1 s).
- finger force peaks: 50-100 % of 5 N (the paper's 0-5 N at every point) on the bellows finger,
  hand and arm alike. On the box finger (FINGER_BODIES: its base-moment cap) 50-100 % of
  min(5 N, 0.12 N m / x): a push on the layer side opens it and compresses its 1.2 mm roof, a
  plate 17.6 mm wide that wrinkles at ~2 % strain (plate buckling, k pi^2 E (t/b)^2 / 12(1 -
  nu^2) ~ 25 kPa); the twin's finer mesh resolves that bifurcation and its Newton cannot pass it
  (e.g. 0.5 N at 73 mm unpressurised), so its protocols keep the base moment below 0.12 N m.
  The bellows' pushes converge over 0-7 N at all four points, at 0 and full pressure, with every
  gap open (meshes/README.md). Points and times are recorded (the contacts list); with the
  contact-location effect the arm really pushes `offset` [m] beside its nominal point.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fem_jax import parametric as pm

FINE_HZ = 200.0  # [Hz] the grid on which loads and instruments are computed
STRIP_ESTIMATOR_POINTS = pm.strip_pad_positions()  # [m] the paper's six force points
ARM_PHASES = (1.0, 3.0, 3.0, 1.0)  # [s] approach, ramp up, ramp down, retract
FINGER_MAX_FORCE = 5.0  # [N] the arm's range (DESIGN.md: 0-5 N)
# each finger body (twin.BODIES["finger"]): its design (arm points, pressure scale) and the
# largest base moment of a push [N m] (inf: none; see the module docstring)
FINGER_BODIES = {"finger": (pm.FingerGeometry(), 0.12), "finger_bellows": (pm.BellowsFingerGeometry(), np.inf)}


def finger_arm_points(body: str) -> np.ndarray:
    """(4,) [m] the arm's known contact points on the finger body."""
    return np.array(FINGER_BODIES[body][0].pad_positions)


def finger_peak(x, rng, body: str):
    """A push's peak force [N] at x [m]: 50-100 % of min(5 N, the body's moment cap / x)."""
    return rng.uniform(0.5, 1.0) * min(FINGER_MAX_FORCE, FINGER_BODIES[body][1] / x)


@dataclass
class LoadHistory:
    """t (n,) [s] uniform; pressure (n,) [Pa]; x (m,) load positions [m]; force (n, m) [N]
    along each load's direction (strip: -z for positive, finger: +z into the bottom face);
    contacts: arm contacts [{"t_start", "t_end", "pad_x_m"}] (nominal points); arm_force
    (n,) the normal force a force-torque sensor behind the arm's tip sees [N] (None: no arm)."""

    t: np.ndarray
    pressure: np.ndarray
    x: np.ndarray
    force: np.ndarray
    contacts: list = field(default_factory=list)
    arm_force: np.ndarray | None = None


def _grid(duration):
    return np.arange(int(round(duration * FINE_HZ)) + 1) / FINE_HZ


def _bump(t, t0, T):
    """sin^2 envelope of duration T starting at t0 (C1, zero outside)."""
    s = np.clip((t - t0) / T, 0.0, 1.0)
    return np.sin(np.pi * s) ** 2


def _ramp(t, t0, T):
    """Raised-cosine step 0 -> 1 over [t0, t0 + T]."""
    s = np.clip((t - t0) / T, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def _pushes(t, rng, x_range, avoid, peak_fn, duration_range=(4.0, 8.0), overlap=2.0):
    """Hand pushes in sequence with random overlap: returns x (m,), force (n, m)."""
    xs, cols = [], []
    t0 = 0.5
    while not xs or t0 < t[-1] - duration_range[0]:  # at least one push, even in a short session
        T = min(rng.uniform(*duration_range), t[-1] - t0)
        while True:
            x = rng.uniform(*x_range)
            if avoid is None or np.min(np.abs(avoid - x)) > 0.003:
                break
        xs.append(x)
        cols.append(peak_fn(x) * _bump(t, t0, T))
        t0 += T / rng.uniform(1.0, overlap)  # next push starts before this one ends
    return np.array(xs), np.stack(cols, 1)


def strip_session(duration: float, rng: np.random.Generator, E: float) -> LoadHistory:
    g = pm.StripGeometry()
    L = g.length
    EI = E * g.width * g.thickness ** 3 / 12

    def peak(x):  # force at x for a tip deflection d (linear cantilever), random side
        d = rng.uniform(0.05, 0.30) * L
        return rng.choice([-1.0, 1.0]) * d * 6 * EI / (x ** 2 * (3 * L - x))

    t = _grid(duration)
    x, f = _pushes(t, rng, (0.015, 0.1155), STRIP_ESTIMATOR_POINTS, peak)
    return LoadHistory(t, np.zeros_like(t), x, f)


def finger_session(session: str, duration: float, rng: np.random.Generator, body: str = "finger") -> LoadHistory:
    """The finger body's (FINGER_BODIES) loads of one session (see the module docstring)."""
    scale = FINGER_BODIES[body][0].pressure_scale
    arm_points = finger_arm_points(body)
    t = _grid(duration)
    if session == "sweep":
        period = duration / 2
        p = 2.0e3 * scale * np.sin(np.pi * np.clip(t, 0, 2 * period) / period) ** 2
        return LoadHistory(t, p, np.zeros(0), np.zeros((len(t), 0)))
    if session == "train":
        knots = np.arange(0.0, duration + 10.0, 10.0)
        levels = rng.uniform(0.8e3 * scale, 1.8e3 * scale, len(knots))
        i = np.clip((t // 10.0).astype(int), 0, len(knots) - 2)
        w = _ramp(t, knots[i], 10.0)
        p = levels[i] * (1 - w) + levels[i + 1] * w
        x, f = _pushes(t, rng, (0.015, 0.080), None, lambda x: finger_peak(x, rng, body))
        return LoadHistory(t, p, x, f)
    if session in ("val", "test"):
        p_hold = (1.5e3 if session == "val" else 1.2e3) * scale
        p = np.full_like(t, p_hold)
        order = rng.permutation(len(arm_points))
        a, up, down, r = ARM_PHASES
        per = a + up + down + r
        n_contacts = int(duration // per)
        if n_contacts < 1:
            raise ValueError(f"finger {session}: {duration} s is shorter than one arm contact ({per} s)")
        xs, cols, contacts = [], [], []
        arm = np.zeros_like(t)
        for k in range(n_contacts):
            x_nom = arm_points[order[k % len(order)]]
            t0 = k * per
            peak = finger_peak(x_nom, rng, body)
            f = peak * (_ramp(t, t0 + a, up) - _ramp(t, t0 + a + up, down))
            xs.append(x_nom)
            cols.append(f)
            arm += f
            contacts.append({"t_start": t0 + a, "t_end": t0 + a + up + down, "pad_x_m": float(x_nom)})
        return LoadHistory(t, p, np.array(xs), np.stack(cols, 1), contacts, arm)
    raise ValueError(f"unknown finger session {session!r}; sweep, train, val or test")
