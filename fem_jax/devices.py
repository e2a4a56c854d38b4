"""A device is data: one TOML description file next to its mesh, loaded into one `Device` value.

The format is documented in meshes/README.md; the strip and the finger ship as meshes/strip.toml
and meshes/finger.toml (written by `python -m fem_jax.parametric` from their parametric
geometry). A user's own soft robot needs a surface (STL, meshed here) or a tetrahedral mesh
(gmsh .msh, .vtu/.vtk, read with meshio) and one such file, no code. Everything downstream --
the model, the inverse problem, the reduced model's training, calibration's chain -- takes a
`Device`; nothing branches on a device's name.

Named sets are geometric selectors, so they hold for any mesh of the body: a node set is the
nodes on a plane, in a box, or on a straight node line (ordered along it); the chamber is every
enclosed cavity of the mesh; point sets (sensor points, markers) are coordinates [m].
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .inverse import InverseSpec, make_spec
from .materials import MATERIAL_ALIASES, MATERIALS
from .mesh import Mesh, MeshError, boundary_faces, mesh_from_stl, read_tet_mesh, with_sets
from .model import FaceLoad, Model, Pad, Params, build_model, make_params

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "meshes"
FORMAT_VERSION = 1
AXES = {"x": 0, "y": 1, "z": 2}
READOUT_KINDS = ("angles", "positions")
CONTACT_MODES = ("all", "one")
REGRESSORS = ("mlp", "cnn_window")  # calibration.regressors: per-frame MLP, or a CNN over recent frames
SET_TOL = 1e-9  # [m] a node lies on a selector's plane or line within this distance


class DeviceError(ValueError):
    """A device description that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Material:
    """law: a name of materials.MATERIALS (SOFA's "small"/"large" accepted); E [Pa], nu [-],
    density [kg/m^3]; identify: which of ("E", "scale") calibration fits."""

    law: str
    E: float
    nu: float
    density: float
    identify: tuple = ("E", "scale")


@dataclass(frozen=True, eq=False)  # hashed by identity: a static argument of jitted functions
class Device:
    """One device, as its description file says (SI units; see meshes/README.md).

    mesh: {"surface": Path, "element", "max_cell" (3,) [m], "min_cell" [m] or None, "grade_at"
    per-axis coordinates or None} (an STL for the voxel mesher) or {"file": Path, "units": m per
    file unit} (a tetrahedral mesh). node_sets / face_sets: name -> selector dict; point_sets:
    name -> (k, 3) [m]. pads: in Params.forces order, each a model.Pad (centre, normal, radius)
    or a model.FaceLoad (a uniform traction on a face). layer_EA [N]: the constraint layer's
    axial stiffness (0: none). pressure_range (lo, hi) [Pa] or None: the chamber pressure, a
    known (measured) actuation. contact_pads: the pads the estimator solves for; contact "all"
    (every one each frame) or "one" (one contact per frame at a known pad, any of them);
    force_range (lo, hi) [N] per pad. readout: the sensor's point set ("set"), its shape-vector
    kind ("angles" [rad] in the x-z plane or "positions" [m]), RMS noise per component, the
    regulariser eps and calibration's regressor (REGRESSORS). nominal: the design load case
    ("pressure" [Pa], "forces" pad -> [N]). reduced: keyword arguments of
    reduced.build_reduced. prescribed: node-set name -> displacement (3,) [m] those nodes are
    held at (besides the clamp)."""

    id: str
    path: Path
    mesh: dict
    material: Material
    node_sets: dict
    face_sets: dict
    point_sets: dict
    pads: tuple
    layer_EA: float
    pressure_range: tuple | None
    contact_pads: tuple
    contact: str
    force_range: tuple
    readout: dict
    nominal: dict
    reduced: dict = field(default_factory=dict)
    prescribed: dict = field(default_factory=dict)

    @property
    def pad_names(self) -> tuple:
        return tuple(p.name for p in self.pads)

    @property
    def has_pressure(self) -> bool:
        return self.pressure_range is not None

    def pad_position(self, name: str) -> np.ndarray:
        """The pad's centre (3,) [m] (a face load has none: DeviceError)."""
        pad = self.pads[self.pad_names.index(name)]
        if isinstance(pad, FaceLoad):
            raise DeviceError(f"{self.path}: pad {name!r} is a face load, not a contact point")
        return np.asarray(pad.centre, float)


# ---------------------------------------------------------------- reading


def _get(table: dict, key: str, where: str, kind=None, default=...):
    if key not in table:
        if default is ...:
            raise DeviceError(f"{where}: missing field {key!r}")
        return default
    value = table[key]
    if kind is not None and not isinstance(value, kind):
        raise DeviceError(f"{where}.{key}: expected {kind.__name__ if isinstance(kind, type) else kind}, "
                          f"got {value!r}")
    return value


def _vector(value, n, where: str) -> np.ndarray:
    try:
        v = np.asarray(value, float)
    except (TypeError, ValueError):
        raise DeviceError(f"{where}: not a list of numbers: {value!r}") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise DeviceError(f"{where}: expected {n} finite numbers, got {value!r}")
    return v


def _points(value, where: str) -> np.ndarray:
    try:
        p = np.asarray(value, float)
    except (TypeError, ValueError):
        raise DeviceError(f"{where}: not a list of [x, y, z] points: {value!r}") from None
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
        raise DeviceError(f"{where}: expected a non-empty list of [x, y, z] points [m], got shape {p.shape}")
    return p


def _range(value, where: str) -> tuple:
    lo, hi = _vector(value, 2, where)
    if lo > hi:
        raise DeviceError(f"{where}: lower bound {lo:g} exceeds upper bound {hi:g}")
    return float(lo), float(hi)


def resolve(device: str | Path) -> Path:
    """A device id of a shipped device ("strip", "finger") or a description file's path."""
    p = Path(device)
    if p.suffix == ".toml":
        return p
    shipped = SHIPPED_DIR / f"{device}.toml"
    if not shipped.exists():
        known = sorted(q.stem for q in SHIPPED_DIR.glob("*.toml"))
        raise DeviceError(f"unknown device {str(device)!r}: neither a .toml file nor a shipped device {known}")
    return shipped


def load(device: str | Path) -> Device:
    """Read and check a device description (a shipped id or a .toml path); DeviceError naming
    the file and the field of the first problem."""
    path = resolve(device)
    if not path.exists():
        raise DeviceError(f"{path}: device file not found")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise DeviceError(f"{path}: not valid TOML: {err}") from None
    w = str(path)
    version = _get(doc, "format", w, int)
    if version != FORMAT_VERSION:
        raise DeviceError(f"{w}.format: version {version} is not supported (this fem_jax reads {FORMAT_VERSION})")
    dev_id = _get(doc, "id", w, str)

    m = _get(doc, "mesh", w, dict)
    if ("surface" in m) == ("file" in m):
        raise DeviceError(f"{w}.mesh: give exactly one of 'surface' (an STL to mesh) or 'file' (a tetrahedral mesh)")
    if "surface" in m:
        mesh = dict(surface=path.parent / _get(m, "surface", f"{w}.mesh", str),
                    element=_get(m, "element", f"{w}.mesh", str, "TET10"),
                    max_cell=tuple(_vector(_get(m, "max_cell", f"{w}.mesh"), 3, f"{w}.mesh.max_cell")),
                    min_cell=_get(m, "min_cell", f"{w}.mesh", (int, float), None),
                    grade_at=(None if "grade_at" not in m else
                              tuple(tuple(float(x) for x in a) for a in _get(m, "grade_at", f"{w}.mesh", list))))
        if np.any(np.asarray(mesh["max_cell"]) <= 0):
            raise DeviceError(f"{w}.mesh.max_cell: cell sizes must be positive [m], got {mesh['max_cell']}")
    else:
        units = _get(m, "units", f"{w}.mesh", str)
        scale = {"m": 1.0, "mm": 1e-3}.get(units)
        if scale is None:
            raise DeviceError(f"{w}.mesh.units: {units!r}; 'm' or 'mm'")
        mesh = dict(file=path.parent / _get(m, "file", f"{w}.mesh", str), units=scale)

    mt = _get(doc, "material", w, dict)
    law = MATERIAL_ALIASES.get(_get(mt, "law", f"{w}.material", str), mt["law"])
    if law not in MATERIALS:
        raise DeviceError(f"{w}.material.law: {mt['law']!r} is not a material law; one of {MATERIALS} or SOFA's "
                          f"{tuple(MATERIAL_ALIASES)}")
    material = Material(law, float(_get(mt, "E", f"{w}.material", (int, float))),
                        float(_get(mt, "nu", f"{w}.material", (int, float))),
                        float(_get(mt, "density", f"{w}.material", (int, float))),
                        tuple(_get(mt, "identify", f"{w}.material", list, ["E", "scale"])))
    if not (material.E > 0 and -1 < material.nu < 0.5 and material.density > 0):
        raise DeviceError(f"{w}.material: need E > 0 [Pa], -1 < nu < 0.5, density > 0 [kg/m^3]; got "
                          f"E={material.E:g}, nu={material.nu:g}, density={material.density:g}")
    if set(material.identify) - {"E", "scale"}:
        raise DeviceError(f"{w}.material.identify: {material.identify}; only 'E' and 'scale' are identifiable")

    node_sets = dict(_get(doc, "node_sets", w, dict))
    if "clamped" not in node_sets:
        raise DeviceError(f"{w}.node_sets: a 'clamped' set is required (no rigid-body motion)")
    for name, sel in node_sets.items():
        _check_node_selector(sel, f"{w}.node_sets.{name}")
    face_sets = dict(_get(doc, "face_sets", w, dict, {}))
    for name, sel in face_sets.items():
        if sel != {"cavity": "all"}:
            raise DeviceError(f"{w}.face_sets.{name}: only {{cavity = \"all\"}} (every enclosed cavity) is supported")
    point_sets = {k: _points(v, f"{w}.point_sets.{k}") for k, v in _get(doc, "point_sets", w, dict).items()}

    pads = []
    for k, pd in enumerate(_get(doc, "pads", w, list, [])):
        pw = f"{w}.pads[{k}]"
        name = _get(pd, "name", pw, str)
        if "face" in pd:  # a uniform traction on a face: { axis, at }, its resultant along `direction`
            face = _get(pd, "face", pw, dict)
            axis = _get(face, "axis", pw + ".face", str)
            if axis not in AXES:
                raise DeviceError(f"{pw}.face.axis: one of {tuple(AXES)}")
            direction = _vector(_get(pd, "direction", pw), 3, pw + ".direction")
            if not np.linalg.norm(direction) > 0:
                raise DeviceError(f"{pw}.direction: a non-zero vector")
            pads.append(FaceLoad(name, AXES[axis], float(_get(face, "at", pw + ".face", (int, float))),
                                 tuple(direction)))
        else:
            pads.append(Pad(name, tuple(_vector(_get(pd, "centre", pw), 3, pw + ".centre")),
                            tuple(_vector(_get(pd, "normal", pw), 3, pw + ".normal")),
                            float(_get(pd, "radius", pw, (int, float)))))
    names = [p.name for p in pads]
    if len(set(names)) != len(names):
        raise DeviceError(f"{w}.pads: pad names repeat: {names}")

    layer = _get(doc, "constraint_layer", w, dict, {})
    layer_EA = float(_get(layer, "EA", f"{w}.constraint_layer", (int, float), 0.0))
    if layer_EA > 0 and "constraint_layer" not in node_sets:
        raise DeviceError(f"{w}.constraint_layer: EA given but no node set 'constraint_layer'")

    act = _get(doc, "actuators", w, dict)
    pressure_range = None
    if "pressure" in act:
        pressure_range = _range(_get(act["pressure"], "range", f"{w}.actuators.pressure"), f"{w}.actuators.pressure.range")
        if "chamber" not in face_sets:
            raise DeviceError(f"{w}.actuators.pressure: a pressure needs a face set 'chamber'")
    c = _get(act, "contact", f"{w}.actuators", dict)
    contact_pads = tuple(_get(c, "pads", f"{w}.actuators.contact", list))
    unknown = [p for p in contact_pads if p not in names]
    if unknown or not contact_pads:
        raise DeviceError(f"{w}.actuators.contact.pads: {unknown or 'empty'} not among the pads {names}")
    contact = _get(c, "per_frame", f"{w}.actuators.contact", str)
    if contact not in CONTACT_MODES:
        raise DeviceError(f"{w}.actuators.contact.per_frame: {contact!r}; one of {CONTACT_MODES}")
    force_range = _range(_get(c, "range", f"{w}.actuators.contact"), f"{w}.actuators.contact.range")

    r = _get(doc, "readout", w, dict)
    readout = dict(set=_get(r, "set", f"{w}.readout", str), kind=_get(r, "kind", f"{w}.readout", str),
                   noise=float(_get(r, "noise", f"{w}.readout", (int, float))),
                   eps=float(_get(r, "eps", f"{w}.readout", (int, float), 1e-6)),
                   regressor=_get(r, "regressor", f"{w}.readout", str, "mlp"))
    if readout["regressor"] not in REGRESSORS:
        raise DeviceError(f"{w}.readout.regressor: {readout['regressor']!r}; one of {REGRESSORS}")
    if readout["set"] not in point_sets:
        raise DeviceError(f"{w}.readout.set: {readout['set']!r} is not a point set {sorted(point_sets)}")
    if readout["kind"] not in READOUT_KINDS:
        raise DeviceError(f"{w}.readout.kind: {readout['kind']!r}; one of {READOUT_KINDS}")
    if not readout["noise"] > 0:
        raise DeviceError(f"{w}.readout.noise: must be a positive RMS [rad or m], got {readout['noise']:g}")
    if "markers" not in point_sets:
        raise DeviceError(f"{w}.point_sets: a 'markers' set is required (what the camera sees)")

    nm = _get(doc, "nominal", w, dict, {})
    forces = dict(_get(nm, "forces", f"{w}.nominal", dict, {}))
    bad = [k for k in forces if k not in names]
    if bad:
        raise DeviceError(f"{w}.nominal.forces: {bad} not among the pads {names}")
    nominal = dict(pressure=float(_get(nm, "pressure", f"{w}.nominal", (int, float), 0.0)),
                   forces={k: float(v) for k, v in forces.items()})
    reduced = dict(_get(doc, "reduced", w, dict, {}))
    unknown = set(reduced) - {"n_samples", "pod_tol", "ecsw_tol", "fraction"}
    if unknown:
        raise DeviceError(f"{w}.reduced: unknown option(s) {sorted(unknown)}")
    prescribed = {}
    for name, d in _get(doc, "prescribed", w, dict, {}).items():
        if name not in node_sets:
            raise DeviceError(f"{w}.prescribed.{name}: not a node set {sorted(node_sets)}")
        prescribed[name] = tuple(_vector(d, 3, f"{w}.prescribed.{name}"))
    return Device(dev_id, path, mesh, material, node_sets, face_sets, point_sets, tuple(pads), layer_EA,
                  pressure_range, contact_pads, contact, force_range, readout, nominal, reduced, prescribed)


def _check_node_selector(sel, where: str) -> None:
    if not isinstance(sel, dict) or len(sel) != 1:
        raise DeviceError(f"{where}: one selector expected (plane, box or line), got {sel!r}")
    kind, arg = next(iter(sel.items()))
    if kind == "plane":
        if _get(arg, "axis", where + ".plane", str) not in AXES:
            raise DeviceError(f"{where}.plane.axis: one of {tuple(AXES)}")
        _get(arg, "at", where + ".plane", (int, float))
    elif kind == "box":
        _vector(_get(arg, "lo", where + ".box"), 3, where + ".box.lo")
        _vector(_get(arg, "hi", where + ".box"), 3, where + ".box.hi")
    elif kind == "line":
        if _get(arg, "along", where + ".line", str) not in AXES:
            raise DeviceError(f"{where}.line.along: one of {tuple(AXES)}")
        _vector(_get(arg, "through", where + ".line"), 3, where + ".line.through")
    else:
        raise DeviceError(f"{where}: unknown selector {kind!r} (plane, box or line)")


# ---------------------------------------------------------------- selectors on a mesh


def select_nodes(mesh: Mesh, sel: dict, where: str) -> np.ndarray:
    """Node indices of a selector: plane {axis, at} (nodes on it), box {lo, hi} (inside it, edges
    included), line {along, through} (nodes on the straight line through a point along an axis,
    ordered along it). MeshError naming the set when it selects nothing."""
    kind, arg = next(iter(sel.items()))
    X = mesh.nodes
    if kind == "plane":
        idx = np.flatnonzero(np.abs(X[:, AXES[arg["axis"]]] - arg["at"]) < SET_TOL)
    elif kind == "box":
        lo, hi = np.asarray(arg["lo"], float), np.asarray(arg["hi"], float)
        idx = np.flatnonzero(np.all((X >= lo - SET_TOL) & (X <= hi + SET_TOL), axis=1))
    else:
        a = AXES[arg["along"]]
        others = [b for b in range(3) if b != a]
        p = np.asarray(arg["through"], float)
        dist = np.linalg.norm(X[:, others] - p[others], axis=1)
        idx = np.flatnonzero(dist < SET_TOL)
        if idx.size < 2:
            near = X[np.argmin(dist), others]
            raise MeshError(f"{where}: no node line along {arg['along']} through {p.tolist()} m "
                            f"(nearest node at {dict(zip([k for k in AXES if AXES[k] != a], near.round(6).tolist()))})")
        idx = idx[np.argsort(X[idx, a], kind="stable")]
    if idx.size == 0:
        raise MeshError(f"{where}: selector {sel} selects no node of mesh {mesh.name!r}")
    return idx


def cavity_faces(mesh: Mesh) -> np.ndarray:
    """Boundary faces (k, 3 or 6) of every enclosed cavity (every boundary surface but the
    outer one, which holds the node of least x), oriented with normals out of the cavity."""
    faces = boundary_faces(mesh)
    tri = faces[:, :3]
    rows = np.repeat(np.arange(len(faces)), 3)
    A = sp.coo_matrix((np.ones(rows.size), (rows, tri.ravel())), shape=(len(faces), mesh.n_nodes)).tocsr()
    _, label = connected_components(A @ A.T, directed=False)  # faces sharing a node
    outer = label[np.flatnonzero((tri == np.argmin(mesh.nodes[:, 0])).any(axis=1))[0]]
    cav = faces[label != outer]
    return cav[:, [0, 2, 1, 5, 4, 3]] if cav.shape[1] == 6 else cav[:, [0, 2, 1]]


# ---------------------------------------------------------------- building


def device_mesh(dev: Device, max_cell=None, min_cell=..., grade_at=..., element=None, refine: int = 1) -> Mesh:
    """The device's mesh with its named sets. For a surface device, max_cell / min_cell /
    grade_at / element override the file's and refine splits every cell of its grid into
    refine**3 (a finer mesh of the same body, nested in the file's)."""
    m = dev.mesh
    if "surface" in m:
        mesh, _, _ = mesh_from_stl(m["surface"], tuple(max_cell or m["max_cell"]), element or m["element"],
                                   name=dev.id, min_cell=m["min_cell"] if min_cell is ... else min_cell,
                                   grade_at=m["grade_at"] if grade_at is ... else grade_at, refine=refine)
    else:
        if max_cell is not None or element is not None or refine != 1:
            raise DeviceError(f"{dev.path}: a device with a mesh file has no mesh options to override")
        mesh = read_tet_mesh(m["file"], m["units"], name=dev.id)
    where = lambda kind, name: f"{dev.path}: {kind} {name!r}"
    node_sets = {k: select_nodes(mesh, s, where("node set", k)) for k, s in dev.node_sets.items()}
    face_sets = {}
    for k in dev.face_sets:
        faces = cavity_faces(mesh)
        if len(faces) == 0:
            raise MeshError(f"{where('face set', k)}: the mesh has no enclosed cavity")
        face_sets[k] = faces
    return with_sets(mesh, node_sets=node_sets, face_sets=face_sets, point_sets=dict(dev.point_sets))


def device_model(dev: Device, material=None, **mesh_options) -> Model:
    """The device's Model: its mesh (mesh_options: see device_mesh), material law (or the given
    law, e.g. a MaterialLaw object), pads and constraint layer."""
    return build_model(device_mesh(dev, **mesh_options), material or dev.material.law, pads=dev.pads,
                       constraint_EA=dev.layer_EA, prescribed=dev.prescribed)


def device_params(model: Model, dev: Device, E=None, scale=1.0, pressure=0.0, forces=None, gravity=(0.0, 0.0, 0.0)) -> Params:
    """Params with the device's material (E overridable [Pa]) and the given loads."""
    m = dev.material
    return make_params(model, E=m.E if E is None else E, nu=m.nu, scale=scale, pressure=pressure, forces=forces,
                       gravity=gravity, density=m.density)


def nominal_params(model: Model, dev: Device) -> Params:
    """Params of the device's nominal load case (its file's [nominal] table)."""
    f = np.zeros(len(model.static.pad_names))
    for name, v in dev.nominal["forces"].items():
        f[model.static.pad_names.index(name)] = v
    return device_params(model, dev, pressure=dev.nominal["pressure"], forces=f)


def nominal_pad(dev: Device) -> str:
    """The contact pad of the nominal load case (the largest nominal force), else the first."""
    f = {k: v for k, v in dev.nominal["forces"].items() if k in dev.contact_pads}
    return max(f, key=lambda k: abs(f[k])) if f else dev.contact_pads[0]


def device_spec(model: Model, dev: Device, params: Params, pads: tuple | str | None = None, **kw) -> InverseSpec:
    """The device's inverse problem: the known chamber pressure (when it has one) and the unknown
    contact forces within force_range, from its readout. pads: the unknown pads (default: every
    contact pad for contact "all"; the nominal load's pad for contact "one", whose estimator
    re-points that pad per frame). kw: InverseSpec options (qp, newton, ...)."""
    if pads is None:
        pads = dev.contact_pads if dev.contact == "all" else (nominal_pad(dev),)
    pads = (pads,) if isinstance(pads, str) else tuple(pads)
    pressure = ("pressure",) if dev.has_pressure else ()
    lo, hi = dev.force_range
    p_lo, p_hi = dev.pressure_range or (0.0, 0.0)
    r = dev.readout
    kw.setdefault("noise", r["noise"])
    kw.setdefault("eps", r["eps"])
    return make_spec(model, params, pressure + pads, (True,) * len(pressure) + (False,) * len(pads),
                     (p_lo,) * len(pressure) + (lo,) * len(pads), (p_hi,) * len(pressure) + (hi,) * len(pads),
                     r["set"], r["kind"], **kw)


def reduced_training(dev: Device) -> dict:
    """Keyword arguments of reduced.build_reduced for the device (its file's [reduced] table)."""
    return dict(dev.reduced)

