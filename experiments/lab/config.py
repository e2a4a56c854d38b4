"""Effect configurations of the synthetic lab: which unmodelled effects are on, how strong, the seed.

A configuration is a small JSON file:

    {"rig": "finger", "body": "finger_bellows", "seed": 7, "keyframe_hz": 2.0,
     "sessions": {"sweep": 16, "train": 40, "val": 32, "test": 32},
     "effects": {"sensor_hysteresis": {"width": 0.04}, "gravity": {"tilt_deg": 3.0}}}

The rig is the bench (its protocols, camera, instruments and effects); the body is the device
on it, by its shipped device id (default: the rig's first body, twin.BODIES). Effects not named are off; a named effect takes its realistic magnitudes for parameters it does
not give. Instrument noise (ADC, pixel, force and pressure noise) is part of every condition,
the no-effect one included: it is not an unmodelled effect but the floor of the measurement.

REALISTIC holds the default magnitudes, fixed before any calibration was tuned on them, with
their source or reasoning (the sensor and instrument figures are documented at their models in
instruments.py).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from . import instruments as ins
from . import twin as tw

# effect -> parameters and their realistic values; comments: source or reasoning
REALISTIC = {
    # 1. Prandtl-Ishlinskii loop width, fraction of full-scale ink strain; no datasheet figure
    #    (reasoning: mid of the 3-5 % reported qualitatively for carbon-ink flex sensors)
    "sensor_hysteresis": {"width": ins.Hysteresis.realistic().width},
    # 2. overshoot-and-relax amplitude [-] and time constant [s]; zero-bend drift [1/min]
    "sensor_drift": {"relax_amplitude": ins.Relaxation.realistic().amplitude,
                     "relax_tau_s": ins.Relaxation.realistic().tau,
                     "drift_per_min": ins.Drift.realistic().rate_per_min},
    # 3. neighbour coupling of segment resistances [-] (tap contacts ~0.3 mm of 10 mm segments)
    "sensor_coupling": {"c": ins.Coupling.realistic().c},
    # 4. Prony terms (g_i = E_i / E_inf, tau_i [s]): printed TPU/elastomers are 20-40 % stiffer
    #    at ~1 Hz than at rest (anchors.md: up to +183 % at high strain rate); a 1 s and a 20 s term
    "viscoelastic": {"prony": [[0.15, 1.0], [0.10, 20.0]]},
    # 5. Yeoh C20/C10 and C30/C10 (the twin's built-in 0.2, 0.0 raised): stiffening by tens of %
    #    at the 5-10 % strains of the finger's walls (reasoning; Yeoh fits of TPU reach C20/C10 ~ 1)
    "material_stiffening": {"c2": 1.5, "c3": 0.5},
    # 6. mount tilt putting g sin(tilt) into the bending plane [deg]: a bench levelled by eye
    "gravity": {"tilt_deg": 3.0},
    # 7. base rotational stiffness [N m/rad]: the clamp lets ~1-2 mm of the body's own length
    #    bend, k ~ EI / l (strip EI = 5e-4 N m^2 at 40 MPa; the finger's section ~2e-2 N m^2)
    "clamp_compliance": {"k_strip": 0.25, "k_finger": 15.0},
    # 8. marker placement error, rms per in-plane axis [m] (stickers placed by hand on a scale)
    "marker_offsets": {"sigma_m": 0.3e-3},
    # 9. the arm's contact point off its nominal one, rms along the finger [m] (arm repeatability
    #    ~0.1 mm, but the pointed tip slides on the curved, moving surface: reasoning)
    "contact_location": {"sigma_m": 1.5e-3},
    # 10. stream latencies relative to true time [s] (USB camera ~50 ms; see instruments.py)
    "time_offset": {k + "_s": v for k, v in ins.REALISTIC_OFFSETS.items()},
    # 11. force-torque bias [N] and drift [N/min] (see instruments.ForceSensor)
    "ft_bias_drift": {"bias_n": ins.ForceSensor.realistic().bias,
                      "drift_n_per_min": ins.ForceSensor.realistic().drift_per_min},
    # 12. side-wall and roof thickness factor [-]: +0.1 mm on 1.2 mm FDM walls (anchors.md: wall
    #     thickness is the largest influence on printed TPU stiffness)
    "wall_thickness": {"scale": 1.08},
}
# physically allowed values of each parameter: (low, high, low_open); a negative hysteresis
# width or clamp stiffness is no effect a lab can have, so it is refused, not recorded
_INF = float("inf")
RANGES = {
    "width": (0.0, 1.0, False), "relax_amplitude": (0.0, 1.0, False), "relax_tau_s": (0.0, _INF, True),
    "drift_per_min": (-1.0, 1.0, False), "c": (0.0, 0.5, False), "c2": (0.0, _INF, False),
    "c3": (0.0, _INF, False), "tilt_deg": (-90.0, 90.0, False), "k_strip": (0.0, _INF, True),
    "k_finger": (0.0, _INF, True), "sigma_m": (0.0, 0.01, False), "bias_n": (-100.0, 100.0, False),
    "drift_n_per_min": (-100.0, 100.0, False), "scale": (0.5, 2.0, False),
}
_OFFSET_RANGE = (-1.0, 1.0, False)  # stream latencies "<stream>_s" [s]
EFFECTS = tuple(REALISTIC)
APPLIES = {
    "strip": tuple(e for e in EFFECTS if e not in ("contact_location", "ft_bias_drift", "wall_thickness")),
    "finger": EFFECTS,
}
# effects that change the body's motion (need their own FEM solves); the others act on the instruments
MECHANICAL = ("viscoelastic", "material_stiffening", "gravity", "wall_thickness", "contact_location")
SESSIONS = {"strip": {"train": 60.0, "val": 20.0, "test": 20.0},
            "finger": {"sweep": 16.0, "train": 40.0, "val": 32.0, "test": 32.0}}
# FEM keyframe rate per rig [Hz]: the finger's loads ramp over >= 3 s (its solves cost ~4x the strip's)
KEYFRAME_HZ = {"strip": 2.5, "finger": 2.0}


class ConfigError(ValueError):
    pass


@dataclass(frozen=True)
class LabConfig:
    """rig; seed (protocols, instruments and effects draw from it); keyframe_hz: rate of the FEM
    solves [Hz] (outputs are interpolated between them); sessions {name: duration [s]};
    effects {name: {param: value}} (on = present); body: the device on the rig, a shipped
    device id among twin.BODIES[rig] ("" = the rig's first)."""

    rig: str
    seed: int = 0
    keyframe_hz: float = 2.5
    sessions: dict = field(default_factory=dict)
    effects: dict = field(default_factory=dict)
    body: str = ""

    def on(self, effect: str) -> bool:
        return effect in self.effects

    def param(self, effect: str, name: str):
        return self.effects[effect][name]

    def to_dict(self) -> dict:
        return asdict(self)


def make_config(rig: str, effects=(), seed: int = 0, sessions=None, keyframe_hz: float | None = None,
                overrides=None, body: str = "") -> LabConfig:
    """A validated config with the named effects at realistic magnitude (overrides: {effect:
    {param: value}} replaces some)."""
    overrides = overrides or {}
    eff = {e: {**REALISTIC.get(e, {}), **overrides.get(e, {})} for e in effects}
    hz = KEYFRAME_HZ.get(rig, 2.5) if keyframe_hz is None else keyframe_hz
    return validate(LabConfig(rig, int(seed), float(hz), dict(sessions or SESSIONS.get(rig, {})), eff, body))


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _check_param(effect: str, name: str, value, source: str) -> None:
    """ConfigError naming the effect and parameter unless value is a number in RANGES (prony: a
    list of [g >= 0, tau > 0 s] pairs)."""
    where = f"{source}: effects.{effect}.{name}"
    if name == "prony":
        if not isinstance(value, (list, tuple)) or not all(isinstance(t, (list, tuple)) and len(t) == 2 for t in value):
            raise ConfigError(f"{where} must be a list of [g, tau_s] pairs, got {value!r}")
        for i, (g, tau) in enumerate(value):
            if not (_number(g, f"{where}[{i}][0]") >= 0 and _number(tau, f"{where}[{i}][1]") > 0):
                raise ConfigError(f"{where}[{i}]: need g >= 0 and tau > 0 s, got g = {g}, tau = {tau}")
        return
    lo, hi, lo_open = RANGES.get(name, _OFFSET_RANGE)
    v = _number(value, where)
    if not ((v > lo if lo_open else v >= lo) and v <= hi):
        raise ConfigError(f"{where} = {v:g} outside its physical range {'(' if lo_open else '['}{lo:g}, {hi:g}]")


def validate(cfg: LabConfig, source: str = "config") -> LabConfig:
    if cfg.rig not in APPLIES:
        raise ConfigError(f"{source}: rig {cfg.rig!r} unknown; the lab has {tuple(APPLIES)}")
    if not cfg.body:
        cfg = replace(cfg, body=tw.BODIES[cfg.rig][0])
    if cfg.body not in tw.BODIES[cfg.rig]:
        raise ConfigError(f"{source}: body {cfg.body!r} is not a body of the {cfg.rig} rig; it has {tw.BODIES[cfg.rig]}")
    for e, params in cfg.effects.items():
        if e not in REALISTIC:
            raise ConfigError(f"{source}: unknown effect {e!r}; known: {EFFECTS}")
        if e not in APPLIES[cfg.rig]:
            raise ConfigError(f"{source}: effect {e!r} does not apply to the {cfg.rig}")
        bad = set(params) - set(REALISTIC[e])
        if bad:
            raise ConfigError(f"{source}: effect {e!r} has unknown parameters {sorted(bad)}; "
                              f"known: {sorted(REALISTIC[e])}")
        for name, value in params.items():
            _check_param(e, name, value, source)
    allowed = set(SESSIONS[cfg.rig])
    if not cfg.sessions or set(cfg.sessions) - allowed:
        raise ConfigError(f"{source}: sessions {sorted(cfg.sessions)} must be a non-empty subset of "
                          f"{sorted(allowed)} for the {cfg.rig}")
    for s, d in cfg.sessions.items():
        if not _number(d, f"{source}: sessions.{s}") > 0:
            raise ConfigError(f"{source}: session {s!r} duration must be > 0 s, got {d}")
    if not _number(cfg.keyframe_hz, f"{source}: keyframe_hz") > 0:
        raise ConfigError(f"{source}: keyframe_hz must be > 0")
    return cfg


def load_config(path) -> LabConfig:
    """Read and validate a JSON effect configuration (ConfigError naming the file and field)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read a JSON config ({exc})") from exc
    unknown = set(raw) - {"rig", "body", "seed", "keyframe_hz", "sessions", "effects"}
    if unknown:
        raise ConfigError(f"{path}: unknown fields {sorted(unknown)}")
    if "rig" not in raw:
        raise ConfigError(f"{path}: field 'rig' is required")
    effects = raw.get("effects", {})
    if not isinstance(effects, dict):
        raise ConfigError(f"{path}: 'effects' must be an object {{effect: {{param: value}}}}")
    overrides = {e: (p or {}) for e, p in effects.items()}
    for e in overrides:
        if e not in REALISTIC:
            raise ConfigError(f"{path}: unknown effect {e!r}; known: {EFFECTS}")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"{path}: seed must be an integer, got {seed!r}")
    cfg = LabConfig(raw["rig"], seed, _number(raw.get("keyframe_hz", KEYFRAME_HZ.get(raw["rig"], 2.5)), f"{path}: keyframe_hz"),
                    dict(raw.get("sessions") or SESSIONS.get(raw["rig"], {})),
                    {e: {**REALISTIC[e], **p} for e, p in overrides.items()}, str(raw.get("body", "")))
    return validate(cfg, str(path))


def realistic_config(rig: str, seed: int = 0, body: str = "") -> LabConfig:
    """The default realistic condition: every effect that applies, at realistic magnitude."""
    return make_config(rig, APPLIES[rig], seed, body=body)
