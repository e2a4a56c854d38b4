"""The two devices of DESIGN.md, the flexible strip and the pneumatic soft finger, as parametric
designs that write device files (fem_jax.devices): an STL surface and its TOML description.

Dimensions below (SI units, documented in meshes/README.md). Frames: x along the body from the
clamped base (x = 0), z the bending direction, y the width. The strip is mounted with its
bending plane (x-z) horizontal, so gravity, when switched on, acts along y by default.

Run `python -m fem_jax.parametric` to rewrite meshes/strip.* and meshes/finger.*; a test checks
that the shipped files are what this module writes. Nothing downstream reads these classes: the
estimator and calibration take the device files.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .devices import SHIPPED_DIR
from .mesh import boxes_to_stl


@dataclass(frozen=True)
class StripGeometry:
    """Printed TPU 95A strip with a sensor slit (the slit and the sensor's own stiffness are
    neglected: the sensor lies on the neutral mid-plane). Lengths [m]."""

    length: float = 0.120
    width: float = 0.010
    thickness: float = 0.002
    sensor_length: float = 0.080
    n_sensor_points: int = 8
    n_markers: int = 11
    n_pads: int = 6
    pad_radius: float = 0.002


@dataclass(frozen=True)
class FingerGeometry:
    """Pneumatic finger: a closed box with one thin-walled chamber over a solid base layer; the
    steel constraint layer lies on the base's bottom face (z = 0), the sensor along it.
    Pressure stretches the chamber's roof and side walls while the layer keeps the bottom at
    its length, so the finger curls towards its base side (-z); the arm pushes the bottom face
    along +z. Lengths [m].

    Sizing (meshes/README.md): the cross-section is chosen so 5 N at mid-length bends the
    finger by ~10 mm at the tip (a stiff, Festo-like finger, as the paper says). Any finger
    stiff enough for that moves < 1 mm at 1.8 kPa, because the pressure moment p A_c h_c is
    ~2 % of the contact moment (and a thin wall's hoop stress shortens it by Poisson
    contraction); so DESIGN.md's pressures are multiplied by FINGER_PRESSURE_SCALE.
    """

    length: float = 0.085
    width: float = 0.020
    height: float = 0.024
    base_thickness: float = 0.003
    side_wall: float = 0.0012
    roof: float = 0.0012
    end_wall: float = 0.002
    sensor_length: float = 0.080
    n_sensor_points: int = 8
    # penalty axial stiffness of the layer [N]: a real 0.2 x 8 mm steel strip has EA = 3.2e5 N,
    # which conditions Newton badly for nothing; 2e4 N keeps the length error T / EA under
    # 0.1 % for layer tensions up to 20 N (reported by the main job and tested)
    layer_EA: float = 2e4
    pad_radius: float = 0.003
    pad_positions: tuple = (0.020, 0.0425, 0.065, 0.080)

    # what write_finger_device asks of a finger design
    @property
    def marker_height(self) -> float:
        return self.base_thickness / 2

    @property
    def pressure_scale(self) -> float:
        return FINGER_PRESSURE_SCALE

    @property
    def description(self) -> str:
        return (f"Pneumatic finger, {self.length * 1e3:g} x {self.width * 1e3:g} x {self.height * 1e3:g} mm, one chamber "
                "over a base with a steel constraint layer, clamped at x = 0")

    def occupancy(self):
        chamber = ((self.end_wall, self.side_wall, self.base_thickness),
                   (self.length - self.end_wall, self.width - self.side_wall, self.height - self.roof))
        return boxes_occupancy([((0, 0, 0), (self.length, self.width, self.height))], [chamber])

    def layer_selector(self) -> dict:
        return dict(line=dict(along="x", through=[0.0, self.width / 2, 0.0]))


@dataclass(frozen=True)
class BellowsFingerGeometry:
    """Bellows (PneuNet-style) pneumatic finger: n_chambers hollow chambers in a row over a solid
    spine, joined by a feed channel inside the spine and separated by open gaps; the steel
    constraint layer lies on the spine's bottom face (z = 0), the sensor along it. Pressure
    pushes each chamber's end walls apart; the layer keeps the bottom at its length, so the
    finger curls towards -z. The arm pushes the bottom face along +z, which bends the finger the
    other way and closes the gaps: the model has no self-contact, so the design keeps them open
    over the whole load range (meshes/README.md gives the sizing and the measured margins).
    Every part is an axis-aligned box, which the voxel mesher represents exactly. Lengths [m].
    """

    length: float = 0.085
    width: float = 0.020
    height: float = 0.030
    spine: float = 0.019          # solid height under the gaps, constraint layer at z = 0
    root: float = 0.006           # solid block at the clamp
    n_chambers: int = 6
    gap: float = 0.0074           # open gap between neighbouring chambers
    end_wall: float = 0.0015      # the walls that unfold under pressure
    side_wall: float = 0.0015
    roof: float = 0.0015
    channel_width: float = 0.008  # feed channel along x at mid-width (as wide as the layer: the
    #                               mesh then has node lines at the layer's edges)
    channel_height: float = 0.002
    channel_cover: float = 0.0015  # spine material over the channel under each gap
    marker_height: float = 0.0015  # markers on the side y = 0 near the layer
    layer_width: float = 0.008    # the steel strip (0.2 x 8 mm) bonded to the bottom face
    sensor_length: float = 0.080
    n_sensor_points: int = 8
    layer_EA: float = 2e4         # as FingerGeometry.layer_EA
    pad_radius: float = 0.003
    pad_positions: tuple = (0.020, 0.0425, 0.065, 0.080)
    # DESIGN.md's pressures (0-1.8 kPa; sweeps 0-2 kPa) times this factor [-], the smallest that
    # moves the tip by >= 20x the marker noise at 1.8 kPa (measured: meshes/README.md)
    pressure_scale: float = 3.0

    @property
    def description(self) -> str:
        return (f"Bellows pneumatic finger, {self.length * 1e3:g} x {self.width * 1e3:g} x {self.height * 1e3:g} mm, "
                f"{self.n_chambers} chambers over a spine with a steel constraint layer, clamped at x = 0")

    def occupancy(self):
        return boxes_occupancy(*_bellows_boxes(self)[:2])

    def layer_selector(self) -> dict:
        # the strip's bottom-face nodes: a membrane, mesh-convergent (model.layer_bars)
        lo, hi = (self.width - self.layer_width) / 2, (self.width + self.layer_width) / 2
        return dict(box=dict(lo=[0.0, lo, 0.0], hi=[self.length, hi, 0.0]))

    @property
    def chamber_length(self) -> float:
        return (self.length - self.root - (self.n_chambers - 1) * self.gap) / self.n_chambers

    def gaps(self) -> list[tuple[float, float]]:
        """(x_lo, x_hi) [m] of each gap between chambers (open above z = spine)."""
        _, _, chambers = _bellows_boxes(self)
        return [(a[1], b[0]) for a, b in zip(chambers[:-1], chambers[1:])]


# default meshes [m] (largest cell per axis; the strip's grid graded from STRIP_MIN_CELL at the
# clamp): measured discretisation errors in README and meshes/README.md
STRIP_MAX_CELL = (0.006, 0.010, 0.002)
STRIP_MIN_CELL = 0.001
FINGER_MAX_CELL = (0.010, 0.009, 0.0105)
FINGER_MIN_CELL = None
BELLOWS_MAX_CELL = (0.005, 0.005, 0.005)  # walls one quadratic element thick, cells <= 5 mm: meshes/README.md

STRIP_MATERIAL = dict(E=30e6, nu=0.45, density=1200.0)   # TPU 95A, anchors.md range 24-247 MPa
FINGER_MATERIAL = dict(E=1.37e6, nu=0.45, density=1100.0)  # the paper's identified E
# DESIGN.md's finger pressures (0-1.8 kPa; sweeps 0-2 kPa; 1.5 and 1.2 kPa) times this factor
# [-]: at 1.8 kPa a finger stiff enough to take 5 N at mid-length moves its tip < 0.3 mm,
# marker-noise level (meshes/README.md); at 18 kPa the default finger moves it ~3 mm
FINGER_PRESSURE_SCALE = 10.0
FINGER_NOMINAL_PRESSURE = 1.8e3 * FINGER_PRESSURE_SCALE  # [Pa]


# ---------------------------------------------------------------- STL writers


def write_strip_stl(g: StripGeometry = StripGeometry(), path: Path | None = None) -> Path:
    path = Path(path or SHIPPED_DIR / "strip.stl")
    boxes_to_stl([0, g.length], [0, g.width], [0, g.thickness], np.ones((1, 1, 1), bool), path)
    return path


def boxes_occupancy(solids, voids):
    """A union of solid boxes minus void boxes as the cells of a rectilinear grid.

    solids, voids: sequences of (lo (3,), hi (3,)) corners [m]. Returns (xs, ys, zs, solid):
    the grid lines (every box face's coordinate, rounded to 1 nm) and the bool (nx, ny, nz)
    occupancy -- what boxes_to_stl writes."""
    boxes = [*solids, *voids]
    lines = [np.unique(np.round([b[k][a] for b in boxes for k in (0, 1)], 9)) for a in range(3)]
    centres = np.stack(np.meshgrid(*[0.5 * (l[1:] + l[:-1]) for l in lines], indexing="ij"), -1)
    inside = lambda box: np.all((centres > np.asarray(box[0])) & (centres < np.asarray(box[1])), axis=-1)
    solid = np.zeros(centres.shape[:3], bool)
    for box in solids:
        solid |= inside(box)
    for box in voids:
        solid &= ~inside(box)
    return (*lines, solid)


def _bellows_boxes(g: "BellowsFingerGeometry"):
    """Solid and void boxes of the bellows finger, and each chamber's x extent (lo, hi) [m]."""
    L, W, H, n = g.length, g.width, g.height, g.n_chambers
    c = g.chamber_length
    x0 = [g.root + i * (c + g.gap) for i in range(n)]
    solids = [((0, 0, 0), (L, W, g.spine)), ((0, 0, 0), (g.root, W, H))]
    solids += [((x, 0, 0), (x + c, W, H)) for x in x0]
    floor = g.spine - g.channel_cover - g.channel_height  # cavities reach down to the feed channel
    voids = [((x + g.end_wall, g.side_wall, floor), (x + c - g.end_wall, W - g.side_wall, H - g.roof)) for x in x0]
    voids.append(((x0[0] + g.end_wall, (W - g.channel_width) / 2, floor),
                  (x0[-1] + c - g.end_wall, (W + g.channel_width) / 2, floor + g.channel_height)))
    return solids, voids, [(x, x + c) for x in x0]


def write_finger_stl(g: FingerGeometry = FingerGeometry(), path: Path | None = None) -> Path:
    """The surface of finger design g (either geometry) as an STL; returns its path."""
    path = Path(path or SHIPPED_DIR / "finger.stl")
    boxes_to_stl(*g.occupancy(), path)
    return path

# ---------------------------------------------------------------- device files


def strip_pad_positions(g: StripGeometry = StripGeometry()) -> np.ndarray:
    """The paper's six uniformly spaced force points x [m] (pad centres, a radius short of each
    sixth of the length)."""
    return g.length * np.arange(1, g.n_pads + 1) / g.n_pads - g.pad_radius


def strip_nominal_force(g: StripGeometry = StripGeometry(), E=STRIP_MATERIAL["E"], deflection=0.2) -> float:
    """Tip force [N] that deflects a linear Euler-Bernoulli strip by `deflection` x length."""
    I = g.width * g.thickness ** 3 / 12
    return 3 * E * I * deflection * g.length / g.length ** 3


# Identifiability (README): with the sensor over 0-80 mm, forces at 78, 98 and 118 mm all bend
# the sensed part with moments linear along it, so one combination of the three (weights
# 0.30, -0.80, 0.52) is invisible: the column-normalised W0 of the paper's six pads has singular
# values 2.4, 0.31, 0.081, 0.025, 0.0065, 2.4e-5 (condition 1e5). Dropping the pad at 98 mm
# leaves five that the sensor tells apart (condition 342); the six stay available as pads.
STRIP_WELL_POSED_PADS = ("f0", "f1", "f2", "f3", "f5")
STRIP_MAX_FORCE = 1.0  # [N] bound on each estimated strip force (120x the nominal tip force)
FINGER_MAX_FORCE = 8.0  # [N] bound on the arm's contact force (protocol peak 5 N)
FINGER_MAX_PRESSURE = 2.2e3 * FINGER_PRESSURE_SCALE  # [Pa] above the 0-2 kPa sweeps (x scale)
# The readouts' RMS noise per component, which decides when a converged estimate is a poor fit
# (inverse.Status.POOR_FIT at 5x): the estimator's per-frame residual RMS with camera-derived
# targets on the bundled test sessions is 0.3-0.65 mm (finger positions) and 3-7 mrad (strip
# angles), model error included; these round it up. Calibration may replace them by
# inverse.residual_noise of its own residuals.
FINGER_READOUT_NOISE = 0.5e-3  # [m]
STRIP_READOUT_NOISE = 0.01  # [rad]


def _toml(v) -> str:
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    return "[" + ", ".join(_toml(x) for x in v) + "]"


def _points_toml(name: str, pts: np.ndarray, comment: str) -> str:
    rows = ",\n    ".join(_toml([float(c) for c in p]) for p in pts)
    return f"# {comment}\n{name} = [\n    {rows},\n]\n"


def _device_toml(dev_id, description, stl, mesh, material, node_sets, face_sets, point_sets, pads, layer_EA,
                 actuators, readout, nominal, reduced) -> str:
    out = [f"# {description}", "# Written by `python -m fem_jax.parametric`; format: meshes/README.md. Lengths [m], SI units.",
           "format = 1", f"id = {_toml(dev_id)}", "", "[mesh]", f"surface = {_toml(stl)}"]
    out += [f"{k} = {_toml(v)}" for k, v in mesh.items()]
    out += ["", "[material]"] + [f"{k} = {_toml(v)}" for k, v in material.items()]
    out += ["", "[node_sets]"] + [f"{k} = {_toml(v)}" for k, v in node_sets.items()]
    if face_sets:
        out += ["", "[face_sets]"] + [f"{k} = {_toml(v)}" for k, v in face_sets.items()]
    out += ["", "[point_sets]"] + [_points_toml(k, v, c) for k, (v, c) in point_sets.items()]
    for p in pads:
        out += ["[[pads]]", f"name = {_toml(p[0])}", f"centre = {_toml(list(map(float, p[1])))}",
                f"normal = {_toml(list(map(float, p[2])))}", f"radius = {_toml(float(p[3]))}", ""]
    if layer_EA:
        out += ["[constraint_layer]", f"EA = {_toml(float(layer_EA))}", ""]
    for name, table in actuators.items():
        out += [f"[actuators.{name}]"] + [f"{k} = {_toml(v)}" for k, v in table.items()] + [""]
    out += ["[readout]"] + [f"{k} = {_toml(v)}" for k, v in readout.items()]
    out += ["", "[nominal]"] + [f"{k} = {_toml(v)}" for k, v in nominal.items()]
    out += ["", "[reduced]"] + [f"{k} = {_toml(v)}" for k, v in reduced.items()]
    return "\n".join(out) + "\n"


def write_strip_device(g: StripGeometry = StripGeometry(), directory: Path | None = None, name: str = "strip",
                       max_cell=STRIP_MAX_CELL, min_cell: float | None = STRIP_MIN_CELL) -> Path:
    """Write <name>.stl and <name>.toml (the strip's device file) into directory (default
    meshes/); returns the .toml path. Sensor points on the mid-plane (orientation effectors),
    markers on the narrow side y = 0 (first 8 over the sensor, last at the tip), the paper's six
    pads on the top face pushing along -z; the estimator solves for the well-posed five."""
    directory = Path(directory or SHIPPED_DIR)
    write_strip_stl(g, directory / f"{name}.stl")
    xs = g.sensor_length * np.arange(1, g.n_sensor_points + 1) / g.n_sensor_points
    sensor = np.stack([xs, np.full_like(xs, g.width / 2), np.full_like(xs, g.thickness / 2)], 1)
    xm = np.concatenate([xs, np.linspace(g.sensor_length, g.length, g.n_markers - g.n_sensor_points + 1)[1:]])
    markers = np.stack([xm, np.zeros_like(xm), np.full_like(xm, g.thickness / 2)], 1)
    pads = [(f"f{k}", (x, g.width / 2, g.thickness), (0.0, 0.0, 1.0), g.pad_radius)
            for k, x in enumerate(strip_pad_positions(g))]
    f_nom = strip_nominal_force(g)
    text = _device_toml(
        name, f"Printed TPU 95A strip, {g.length * 1e3:g} x {g.width * 1e3:g} x {g.thickness * 1e3:g} mm, clamped at x = 0",
        f"{name}.stl",
        dict(element="TET10", max_cell=list(max_cell), **({} if min_cell is None else dict(min_cell=min_cell)),
             grade_at=[[0.0], [], []]),
        # E and scale not identified: hand pushes only, no force data, gravity off
        dict(law="neo_hookean", **STRIP_MATERIAL, identify=[]),
        dict(clamped=dict(plane=dict(axis="x", at=0.0))), {},
        dict(sensor=(sensor, "sensor points on the mid-plane (the slit and the sensor's stiffness neglected)"),
             markers=(markers, "camera markers on the narrow side y = 0 at mid-thickness, the last at the tip"),
             tip=(markers[-1:], "the tip (deflection figures)")),
        pads, 0.0,
        dict(contact=dict(pads=list(STRIP_WELL_POSED_PADS), per_frame="all", range=[-STRIP_MAX_FORCE, STRIP_MAX_FORCE])),
        dict(set="sensor", kind="angles", noise=STRIP_READOUT_NOISE, eps=1e-6, regressor="cnn_window"),
        # ~20 % tip deflection (linear beam estimate) on the last pad
        dict(forces={f"f{g.n_pads - 1}": f_nom}),
        # the box is +-1 N a pad, 120x the nominal force: train on the working range, each pad
        # within +-3x the nominal force
        dict(n_samples=48, pod_tol=1e-4, ecsw_tol=1e-3, fraction=3 * f_nom / STRIP_MAX_FORCE))
    path = directory / f"{name}.toml"
    path.write_text(text)
    return path


def write_finger_device(g: FingerGeometry = FingerGeometry(), directory: Path | None = None, name: str = "finger",
                        max_cell=FINGER_MAX_CELL, min_cell: float | None = FINGER_MIN_CELL) -> Path:
    """Write <name>.stl and <name>.toml (the device file of finger design g: a FingerGeometry or a
    BellowsFingerGeometry) into directory (default meshes/); returns the .toml path. Chamber:
    every enclosed cavity; constraint layer: the bottom node line at mid-width, the sensor points
    on it; markers on the side y = 0 at g.marker_height (last at the tip); pads on the bottom
    face where the arm pushes along +z, one contact a frame; pressures are DESIGN.md's times
    g.pressure_scale."""
    directory = Path(directory or SHIPPED_DIR)
    write_finger_stl(g, directory / f"{name}.stl")
    xs = g.sensor_length * np.arange(1, g.n_sensor_points + 1) / g.n_sensor_points
    sensor = np.stack([xs, np.full_like(xs, g.width / 2), np.zeros_like(xs)], 1)
    xm = np.concatenate([xs, [g.length]])
    markers = np.stack([xm, np.zeros_like(xm), np.full_like(xm, g.marker_height)], 1)
    pads = [(f"x{int(round(x * 1e3))}mm", (x, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius) for x in g.pad_positions]
    mid = pads[int(np.argmin(np.abs(np.asarray(g.pad_positions) - g.length / 2)))][0]
    text = _device_toml(
        name, g.description, f"{name}.stl",
        dict(element="TET10", max_cell=list(max_cell), **({} if min_cell is None else dict(min_cell=min_cell))),
        dict(law="neo_hookean", **FINGER_MATERIAL, identify=["E", "scale"]),
        dict(clamped=dict(plane=dict(axis="x", at=0.0)),
             constraint_layer=g.layer_selector()),
        dict(chamber=dict(cavity="all")),
        dict(sensor=(sensor, "sensor points on the constraint layer"),
             markers=(markers, "camera markers on the side y = 0 at mid-base height, the last at the tip"),
             tip=(markers[-1:], "the tip (deflection figures)")),
        pads, g.layer_EA,
        dict(pressure=dict(range=[0.0, 2.2e3 * g.pressure_scale]),
             contact=dict(pads=[p[0] for p in pads], per_frame="one", range=[0.0, FINGER_MAX_FORCE])),
        dict(set="sensor", kind="positions", noise=FINGER_READOUT_NOISE, eps=1e-8, regressor="mlp"),
        # 1.8 kPa x the pressure scale plus 5 N at mid-length
        dict(pressure=1.8e3 * g.pressure_scale, forces={mid: 5.0}),
        dict(n_samples=36, pod_tol=1e-4, ecsw_tol=1e-4))
    path = directory / f"{name}.toml"
    path.write_text(text)
    return path


if __name__ == "__main__":
    print(write_strip_device(), write_finger_device(),
          write_finger_device(BellowsFingerGeometry(), name="finger_bellows", max_cell=BELLOWS_MAX_CELL))
