"""The two devices of DESIGN.md: the flexible strip and the pneumatic soft finger.

Geometry is parametric (dimensions below, SI units, documented in meshes/README.md), written
as STL surfaces into meshes/ and meshed from those STL files (fem_jax.mesh). Frames: x along
the body from the clamped base (x = 0), z the bending direction, y the width. The strip is
mounted with its bending plane (x-z) horizontal, so gravity, when switched on, acts along y
by default.

Run `python -m fem_jax.devices` to rewrite the STL files in meshes/.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi

from .mesh import Mesh, MeshError, boundary_faces, boxes_to_stl, face_centroids_normals, mesh_from_stl, with_sets
from .inverse import make_spec
from .model import Model, Pad, Params, build_model, make_params

MESH_DIR = Path(__file__).resolve().parent.parent / "meshes"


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


# default meshes [m] (largest cell per axis; the strip's grid graded from STRIP_MIN_CELL at the
# clamp): measured discretisation errors in README and meshes/README.md
STRIP_MAX_CELL = (0.006, 0.010, 0.002)
STRIP_MIN_CELL = 0.001
FINGER_MAX_CELL = (0.010, 0.009, 0.0105)
FINGER_MIN_CELL = None

STRIP_MATERIAL = dict(E=30e6, nu=0.45, density=1200.0)   # TPU 95A, anchors.md range 24-247 MPa
FINGER_MATERIAL = dict(E=1.37e6, nu=0.45, density=1100.0)  # the paper's identified E
# DESIGN.md's finger pressures (0-1.8 kPa; sweeps 0-2 kPa; 1.5 and 1.2 kPa) times this factor
# [-]: at 1.8 kPa a finger stiff enough to take 5 N at mid-length moves its tip < 0.3 mm,
# marker-noise level (meshes/README.md); at 18 kPa the default finger moves it ~3 mm
FINGER_PRESSURE_SCALE = 10.0
FINGER_NOMINAL_PRESSURE = 1.8e3 * FINGER_PRESSURE_SCALE  # [Pa]


# ---------------------------------------------------------------- STL writers


def write_strip_stl(g: StripGeometry = StripGeometry(), path: Path | None = None) -> Path:
    path = Path(path or MESH_DIR / "strip.stl")
    boxes_to_stl([0, g.length], [0, g.width], [0, g.thickness], np.ones((1, 1, 1), bool), path)
    return path


def _finger_occupancy(g: FingerGeometry):
    xs = np.array([0, g.end_wall, g.length - g.end_wall, g.length])
    ys = np.array([0, g.side_wall, g.width - g.side_wall, g.width])
    zs = np.array([0, g.base_thickness, g.height - g.roof, g.height])
    solid = np.ones((3, 3, 3), bool)
    solid[1, 1, 1] = False  # the chamber
    return xs, ys, zs, solid


def write_finger_stl(g: FingerGeometry = FingerGeometry(), path: Path | None = None) -> Path:
    path = Path(path or MESH_DIR / "finger.stl")
    xs, ys, zs, solid = _finger_occupancy(g)
    boxes_to_stl(xs, ys, zs, solid, path)
    return path


# ---------------------------------------------------------------- named sets


def _nodes_on(mesh: Mesh, axis: int, value: float, tol: float = 1e-9) -> np.ndarray:
    return np.flatnonzero(np.abs(mesh.nodes[:, axis] - value) < tol)


def _chamber_faces(mesh: Mesh, lines, solid) -> np.ndarray:
    """Boundary faces bordering an enclosed void (a void component of the grid that does not
    touch the bounding box), oriented with normals out of the cavity."""
    labels, n = ndi.label(~solid)
    outside = set(np.unique(np.concatenate([labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(),
                                            labels[:, -1].ravel(), labels[:, :, 0].ravel(),
                                            labels[:, :, -1].ravel()])))
    cavity = np.isin(labels, [k for k in range(1, n + 1) if k not in outside])
    faces = boundary_faces(mesh)
    cen, nrm, _ = face_centroids_normals(mesh.nodes, faces)
    probe = cen + 1e-7 * nrm  # just across the face, inside the neighbouring cell
    idx = [np.clip(np.searchsorted(l, probe[:, a]) - 1, 0, len(l) - 2) for a, l in enumerate(lines)]
    inside_box = np.all([(probe[:, a] > l[0]) & (probe[:, a] < l[-1]) for a, l in enumerate(lines)], axis=0)
    on_cavity = inside_box & cavity[idx[0], idx[1], idx[2]]
    return faces[on_cavity][:, [0, 2, 1, 5, 4, 3]]  # flip: normals out of the cavity


def strip_mesh(max_cell=STRIP_MAX_CELL, element="TET10", g: StripGeometry = StripGeometry(),
               stl: Path | None = None, min_cell: float | None = STRIP_MIN_CELL) -> Mesh:
    """Mesh the strip STL (written if absent) with named sets: clamped (x = 0), sensor points on
    the mid-plane (orientation effectors), markers on the narrow side y = 0 (first 8 over the
    sensor, last at the tip). min_cell [m]: cells along x grow from this size at the clamp, where
    the clamped edge's stress singularity sits (None: uniform)."""
    stl = Path(stl or MESH_DIR / "strip.stl")
    if not stl.exists():
        write_strip_stl(g, stl)
    mesh, _, _ = mesh_from_stl(stl, max_cell, element, name="strip", min_cell=min_cell,
                               grade_at=((0.0,), (), ()))
    xs = g.sensor_length * np.arange(1, g.n_sensor_points + 1) / g.n_sensor_points
    sensor = np.stack([xs, np.full_like(xs, g.width / 2), np.full_like(xs, g.thickness / 2)], 1)
    n_cov = g.n_sensor_points
    xm = np.concatenate([xs, np.linspace(g.sensor_length, g.length, g.n_markers - n_cov + 1)[1:]])
    markers = np.stack([xm, np.zeros_like(xm), np.full_like(xm, g.thickness / 2)], 1)
    return with_sets(mesh, node_sets={"clamped": _nodes_on(mesh, 0, 0.0)},
                     point_sets={"sensor": sensor, "markers": markers, "tip": markers[-1:]})


def strip_pads(g: StripGeometry = StripGeometry()) -> tuple:
    """The paper's six uniformly spaced forces, as pads on the top face pushing along -z."""
    xs = g.length * np.arange(1, g.n_pads + 1) / g.n_pads - g.pad_radius
    return tuple(Pad(f"f{k}", (x, g.width / 2, g.thickness), (0.0, 0.0, 1.0), g.pad_radius)
                 for k, x in enumerate(xs))


def finger_mesh(max_cell=FINGER_MAX_CELL, element="TET10", g: FingerGeometry = FingerGeometry(),
                stl: Path | None = None, min_cell: float | None = FINGER_MIN_CELL, grade_at: tuple | None = None) -> Mesh:
    """Mesh the finger STL with named sets: clamped (x = 0), chamber faces, the constraint
    layer (bottom nodes on the mid-width line, ordered along x), sensor points on it,
    markers on the side y = 0 at mid-base height (last at the tip)."""
    stl = Path(stl or MESH_DIR / "finger.stl")
    if not stl.exists():
        write_finger_stl(g, stl)
    mesh, lines, solid = mesh_from_stl(stl, max_cell, element, name="finger", min_cell=min_cell, grade_at=grade_at)
    bottom = _nodes_on(mesh, 2, 0.0)
    y_line = mesh.nodes[bottom, 1][np.argmin(np.abs(mesh.nodes[bottom, 1] - g.width / 2))]
    layer = bottom[np.abs(mesh.nodes[bottom, 1] - y_line) < 1e-9]
    layer = layer[np.argsort(mesh.nodes[layer, 0])]
    if layer.size < 2:
        raise MeshError("finger mesh: no node line for the constraint layer")
    xs = g.sensor_length * np.arange(1, g.n_sensor_points + 1) / g.n_sensor_points
    sensor = np.stack([xs, np.full_like(xs, y_line), np.zeros_like(xs)], 1)
    xm = np.concatenate([xs, [g.length]])
    markers = np.stack([xm, np.zeros_like(xm), np.full_like(xm, g.base_thickness / 2)], 1)
    chamber = _chamber_faces(mesh, lines, solid)
    return with_sets(mesh, node_sets={"clamped": _nodes_on(mesh, 0, 0.0), "constraint_layer": layer},
                     face_sets={"chamber": chamber},
                     point_sets={"sensor": sensor, "markers": markers, "tip": markers[-1:]})


def finger_pads(g: FingerGeometry = FingerGeometry()) -> tuple:
    """Contact pads on the bottom (constraint-layer) face where the arm pushes along +z."""
    return tuple(Pad(f"x{int(round(x * 1e3))}mm", (x, g.width / 2, 0.0), (0.0, 0.0, -1.0), g.pad_radius)
                 for x in g.pad_positions)


def strip_model(material="neo_hookean", max_cell=STRIP_MAX_CELL, element="TET10",
                g: StripGeometry = StripGeometry(), min_cell: float | None = STRIP_MIN_CELL) -> Model:
    """min_cell [m]: grading at the clamp (see strip_mesh; None: uniform)."""
    return build_model(strip_mesh(max_cell, element, g, min_cell=min_cell), material, pads=strip_pads(g))


def finger_model(material="neo_hookean", max_cell=FINGER_MAX_CELL, element="TET10",
                 g: FingerGeometry = FingerGeometry(), min_cell: float | None = FINGER_MIN_CELL,
                 grade_at: tuple | None = None) -> Model:
    """min_cell [m]: grade the grid from this size (None: uniform, the default); grade_at: per
    axis the coordinates [m] to grade towards (None: every wall). meshes/README.md has the
    accuracy of each."""
    return build_model(finger_mesh(max_cell, element, g, min_cell=min_cell, grade_at=grade_at), material,
                       pads=finger_pads(g), constraint_EA=g.layer_EA)


def strip_nominal_force(g: StripGeometry = StripGeometry(), E=STRIP_MATERIAL["E"], deflection=0.2) -> float:
    """Tip force [N] that deflects a linear Euler-Bernoulli strip by `deflection` x length."""
    I = g.width * g.thickness ** 3 / 12
    return 3 * E * I * deflection * g.length / g.length ** 3


def nominal_params(model: Model, device: str) -> Params:
    """DESIGN.md's nominal loads: strip, a tip force for ~20 % tip deflection (linear beam
    estimate, on the last pad); finger, 1.8 kPa (x FINGER_PRESSURE_SCALE) plus 5 N at mid-length."""
    if device == "strip":
        f = np.zeros(len(model.static.pad_names))
        f[-1] = strip_nominal_force()
        return make_params(model, forces=f, **STRIP_MATERIAL)
    if device == "finger":
        f = np.zeros(len(model.static.pad_names))
        f[model.static.pad_names.index("x42mm")] = 5.0
        return make_params(model, pressure=FINGER_NOMINAL_PRESSURE, forces=f, **FINGER_MATERIAL)
    raise ValueError(f"unknown device {device!r}; 'strip' or 'finger'")


if __name__ == "__main__":
    print(write_strip_stl(), write_finger_stl())


# ---------------------------------------------------------------- inverse-problem defaults

FINGER_MAX_FORCE = 8.0  # [N] bound on the arm's contact force (protocol peak 5 N)
FINGER_MAX_PRESSURE = 2.2e3 * FINGER_PRESSURE_SCALE  # [Pa] above the 0-2 kPa sweeps (x scale)


# The readouts' RMS noise per component, which decides when a converged estimate is a poor fit
# (inverse.Status.POOR_FIT at 5x): the estimator's per-frame residual RMS with camera-derived
# targets on the bundled test sessions is 0.3-0.65 mm (finger positions) and 3-7 mrad (strip
# angles), model error included; these round it up. Calibration may replace them by
# inverse.residual_noise of its own residuals.
FINGER_READOUT_NOISE = 0.5e-3  # [m]
STRIP_READOUT_NOISE = 0.01  # [rad]


def finger_spec(model: Model, params: Params, pad: str = "x42mm", eps: float = 1e-8, **kw):
    """The finger's inverse problem: known chamber pressure (an equality each frame) and the
    unknown contact force at the known pad, 0..FINGER_MAX_FORCE, from the sensor points'
    bending-plane positions."""
    kw.setdefault("noise", FINGER_READOUT_NOISE)
    return make_spec(model, params, ("pressure", pad), (True, False), (0.0, 0.0),
                     (FINGER_MAX_PRESSURE, FINGER_MAX_FORCE), "sensor", "positions", eps=eps, **kw)


# Identifiability (README): with the sensor over 0-80 mm, forces at 78, 98 and 118 mm all bend
# the sensed part with moments linear along it, so one combination of the three (weights
# 0.30, -0.80, 0.52) is invisible: the column-normalised W0 of the paper's six pads has singular
# values 2.4, 0.31, 0.081, 0.025, 0.0065, 2.4e-5 (condition 1e5). Dropping the pad at 98 mm
# leaves five that the sensor tells apart (condition 342); the six stay available.
STRIP_WELL_POSED_PADS = ("f0", "f1", "f2", "f3", "f5")


def strip_spec(model: Model, params: Params, pads: tuple | None = None, f_max: float = 1.0,
               eps: float = 1e-6, **kw):
    """The strip's inverse problem: unknown pad forces, each within +-f_max [N], from the sensor
    points' tangent angles. pads: default STRIP_WELL_POSED_PADS (18, 38, 58, 78, 118 mm); pass
    the six of strip_pads() for the paper's set (rank-deficient: the regulariser splits the
    invisible combination)."""
    pads = tuple(pads or STRIP_WELL_POSED_PADS)
    n = len(pads)
    kw.setdefault("noise", STRIP_READOUT_NOISE)
    return make_spec(model, params, pads, (False,) * n, (-f_max,) * n, (f_max,) * n, "sensor", "angles",
                     eps=eps, **kw)


# ---------------------------------------------------------------- reduced-model defaults

def reduced_training(device: str, spec) -> dict:
    """Keyword arguments of `reduced.build_reduced` for a device's inverse problem `spec`:
    training samples, the basis' relative projection error and ECSW's relative force-fit error
    (README: the accuracy and speed they give). The strip's box is +-1 N a pad, 120x the force
    of the nominal 20 % tip deflection, so it trains on the working range, each pad within +-3x
    that force; the finger trains on its whole box."""
    if device == "strip":
        return dict(n_samples=48, pod_tol=1e-4, ecsw_tol=1e-3,
                    fraction=3 * strip_nominal_force() / float(np.max(np.abs(spec.upper))))
    if device == "finger":
        return dict(n_samples=36, pod_tol=1e-4, ecsw_tol=1e-4)
    raise ValueError(f"unknown device {device!r}; 'strip' or 'finger'")
