"""Devices as data: the shipped files, the format's errors, meshes from other tools, and a third
device defined only by files written here (no package code knows it)."""
import re

import jax.numpy as jnp
import numpy as np
import pytest

import fem_jax as fj
from fem_jax import batch as bt
from fem_jax import devices as dv
from fem_jax import inverse as inv
from fem_jax import parametric as pm
from fem_jax import reduced as rd
from fem_jax.mesh import MeshError, read_tet_mesh, write_tet_mesh


def test_shipped_device_files_are_what_the_parametric_designs_write(tmp_path):
    bellows = lambda directory: pm.write_finger_device(pm.BellowsFingerGeometry(), directory, "finger_bellows",
                                                       max_cell=pm.BELLOWS_MAX_CELL)
    for write, name in ((pm.write_strip_device, "strip"), (pm.write_finger_device, "finger"), (bellows, "finger_bellows")):
        path = write(directory=tmp_path)
        assert path.read_text() == (dv.SHIPPED_DIR / f"{name}.toml").read_text()
        assert (tmp_path / f"{name}.stl").read_bytes() == (dv.SHIPPED_DIR / f"{name}.stl").read_bytes()


def test_the_finger_file_selects_its_sets_geometrically():
    """Cavity, node line and clamp from selectors: the same sets the parametric builder knows."""
    dev = dv.load("finger")
    mesh = dv.device_mesh(dev)
    g = pm.FingerGeometry()
    layer = mesh.nodes[mesh.node_sets["constraint_layer"]]
    assert np.allclose(layer[:, 1:], [g.width / 2, 0.0]) and np.all(np.diff(layer[:, 0]) > 0)
    assert np.isclose(layer[0, 0], 0.0) and np.isclose(layer[-1, 0], g.length)
    model = fj.build_model(mesh, dev.material.law, pads=dev.pads, constraint_EA=dev.layer_EA)
    cavity = (g.length - 2 * g.end_wall) * (g.width - 2 * g.side_wall) * (g.height - g.roof - g.base_thickness)
    assert np.isclose(float(model.chamber_v0), cavity, rtol=1e-9)
    assert np.allclose(mesh.nodes[mesh.node_sets["clamped"], 0], 0.0)


GOOD = """\
format = 1
id = "paddle"

[mesh]
surface = "paddle.stl"
element = "TET10"
max_cell = [0.005, 0.004, 0.002]

[material]
law = "neo_hookean"
E = 30e6
nu = 0.45
density = 1200.0

[node_sets]
clamped = { plane = { axis = "x", at = 0.0 } }

[point_sets]
sensor = [[0.01, 0.008, 0.001], [0.02, 0.008, 0.001], [0.03, 0.008, 0.001],
          [0.04, 0.008, 0.001], [0.05, 0.008, 0.001], [0.06, 0.008, 0.001]]
markers = [[0.01, 0.008, 0.002], [0.02, 0.008, 0.002], [0.03, 0.008, 0.002], [0.04, 0.008, 0.002],
           [0.05, 0.008, 0.002], [0.06, 0.008, 0.002], [0.07, 0.008, 0.002]]
tip = [[0.07, 0.008, 0.002]]

[[pads]]
name = "p45"
centre = [0.045, 0.008, 0.002]
normal = [0.0, 0.0, 1.0]
radius = 0.002

[[pads]]
name = "p65"
centre = [0.065, 0.008, 0.002]
normal = [0.0, 0.0, 1.0]
radius = 0.002

[actuators.contact]
pads = ["p45", "p65"]
per_frame = "all"
range = [-0.05, 0.05]

[readout]
set = "sensor"
kind = "angles"
noise = 0.01

[nominal]
forces = { p65 = 0.01 }

[reduced]
n_samples = 24
pod_tol = 1e-4
ecsw_tol = 1e-3
fraction = 0.4
"""


def _paddle_surface(path):
    """A paddle, 70 mm long and 2 mm thick: a 16 mm wide base (0-20 mm) and an 8 mm wide arm, as
    two closed boxes from trimesh (touching, not fused: the voxel mesher's winding number counts
    each once)."""
    import trimesh

    base = trimesh.creation.box(extents=(0.020, 0.016, 0.002))
    base.apply_translation((0.010, 0.008, 0.001))
    arm = trimesh.creation.box(extents=(0.050, 0.008, 0.002))
    arm.apply_translation((0.045, 0.008, 0.001))
    trimesh.util.concatenate([base, arm]).export(str(path))


@pytest.fixture(scope="module")
def paddle(tmp_path_factory):
    d = tmp_path_factory.mktemp("paddle")
    _paddle_surface(d / "paddle.stl")
    (d / "paddle.toml").write_text(GOOD)
    return dv.load(d / "paddle.toml")


def test_a_third_device_round_trips_through_both_estimators(paddle):
    """build -> nominal solve -> reduced training -> the sequential (full) and batched (reduced)
    estimators recover the forces of frames made by the full model; no package code knows it."""
    model = dv.device_model(paddle)
    vol = (0.020 * 0.016 + 0.050 * 0.008) * 0.002
    assert np.isclose(float(np.sum(model.nodal_volume)), vol, rtol=1e-9)
    res, U = fj.solve_full(model, dv.nominal_params(model, paddle))
    assert bool(res.converged)
    tip = float(fj.effector_positions(model, U, "tip")[0, 2] - 0.002)
    assert tip < -1e-3  # 0.01 N pushes the tip down by millimetres (+z pad normal: force along -z)

    p = dv.device_params(model, paddle)
    spec = dv.device_spec(model, paddle, p, qp="jax")
    assert spec.actuators == ("p45", "p65") and spec.readout == "angles"
    f = np.array([[0.004, -0.002], [-0.003, 0.006], [0.0, 0.008], [0.005, 0.001]])  # [N] inside the training box
    targets = []
    for fk in f:
        _, Uk = fj.solve_full(model, p._replace(forces=jnp.asarray(fk)))
        targets.append(np.asarray(inv.readout(model, spec, Uk)))
    targets = np.array(targets)
    seq = inv.estimate_sequence(model, spec, p, targets, np.zeros((len(f), 0)), progress=False)
    assert all(int(r.status) == inv.Status.CONVERGED for r in seq)
    np.testing.assert_allclose(np.array([np.asarray(r.lam) for r in seq]), f, atol=2e-3 * 0.01)

    rm = rd.build_reduced(model, spec, p, **dv.reduced_training(paddle), n_predictors=32, progress=False)
    out = bt.estimate_batch(rm, spec, p, targets, None)
    assert np.all(np.asarray(out.status) == inv.Status.CONVERGED)
    np.testing.assert_allclose(np.asarray(out.lam), f, atol=0.02 * 0.01)  # the reduced model's own error


@pytest.mark.parametrize("suffix, element", [(".msh", "TET10"), (".vtu", "TET10"), (".vtu", "TET4")])
def test_a_device_from_a_tetrahedral_mesh_file_is_the_same_body(paddle, tmp_path, suffix, element):
    """The paddle's mesh written by meshio (gmsh .msh, VTK .vtu) and read back through a device
    file gives the same nodes, cells and named sets; a mesh in mm with units = "mm" too."""
    mesh = dv.device_mesh(paddle, element=element)
    scaled = fj.Mesh(mesh.nodes * 1e3, mesh.cells, mesh.element)
    write_tet_mesh(scaled, tmp_path / f"paddle{suffix}")
    text = GOOD.replace('surface = "paddle.stl"\nelement = "TET10"\nmax_cell = [0.005, 0.004, 0.002]',
                        f'file = "paddle{suffix}"\nunits = "mm"')
    (tmp_path / "paddle.toml").write_text(text)
    again = dv.device_mesh(dv.load(tmp_path / "paddle.toml"))
    assert again.element == element
    np.testing.assert_allclose(again.nodes, mesh.nodes, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(again.cells, mesh.cells)
    np.testing.assert_array_equal(again.node_sets["clamped"], mesh.node_sets["clamped"])


def _device_with(tmp_path, old, new, stl=True):
    if stl:
        _paddle_surface(tmp_path / "paddle.stl")
    assert old in GOOD
    (tmp_path / "paddle.toml").write_text(GOOD.replace(old, new))
    return tmp_path / "paddle.toml"


@pytest.mark.parametrize("old, new, message", [
    ("format = 1", "format = 7", r"paddle\.toml\.format: version 7 is not supported"),
    ('id = "paddle"\n', "", r"paddle\.toml: missing field 'id'"),
    ("E = 30e6", "E = -30e6", r"paddle\.toml\.material: need E > 0 \[Pa\]"),
    ('law = "neo_hookean"', 'law = "rubbery"', r"paddle\.toml\.material\.law: 'rubbery' is not a material law"),
    ("clamped = {", "held = {", r"paddle\.toml\.node_sets: a 'clamped' set is required"),
    ('axis = "x"', 'axis = "w"', r"paddle\.toml\.node_sets\.clamped\.plane\.axis: one of"),
    ('pads = ["p45", "p65"]', 'pads = ["p45", "p99"]', r"paddle\.toml\.actuators\.contact\.pads: \['p99'\] not among"),
    ('per_frame = "all"', 'per_frame = "some"', r"paddle\.toml\.actuators\.contact\.per_frame: 'some'"),
    ('kind = "angles"', 'kind = "curvatures"', r"paddle\.toml\.readout\.kind: 'curvatures'"),
    ("range = [-0.05, 0.05]", "range = [0.05, -0.05]", r"paddle\.toml\.actuators\.contact\.range: lower bound"),
    ("max_cell = [0.005, 0.004, 0.002]", "max_cell = [0.005, 0.004]", r"paddle\.toml\.mesh\.max_cell: expected 3"),
    ("[reduced]\n", "[reduced]\nmodes = 4\n", r"paddle\.toml\.reduced: unknown option\(s\) \['modes'\]"),
    ("noise = 0.01", "noise = 0.0", r"paddle\.toml\.readout\.noise: must be a positive RMS"),
    ("[actuators.contact]", "[actuators.pressure]\nrange = [0.0, 1e4]\n\n[actuators.contact]",
     r"paddle\.toml\.actuators\.pressure: a pressure needs a face set 'chamber'"),
])
def test_device_file_errors_name_the_file_and_the_field(tmp_path, old, new, message):
    with pytest.raises(dv.DeviceError, match=message):
        dv.load(_device_with(tmp_path, old, new, stl=False))


def test_selectors_that_select_nothing_are_named(tmp_path):
    path = _device_with(tmp_path, 'clamped = { plane = { axis = "x", at = 0.0 } }',
                        'clamped = { plane = { axis = "x", at = -0.01 } }')
    with pytest.raises(MeshError, match=r"paddle\.toml: node set 'clamped': selector .* selects no node"):
        dv.device_mesh(dv.load(path))
    path = _device_with(tmp_path, "[point_sets]", '[face_sets]\nchamber = { cavity = "all" }\n\n[point_sets]')
    with pytest.raises(MeshError, match=r"face set 'chamber'.*: the mesh has no enclosed cavity"):
        dv.device_mesh(dv.load(path))
    line = 'layer = { line = { along = "x", through = [0.0, 0.0081, 0.0] } }'
    path = _device_with(tmp_path, 'clamped = {', line + '\nclamped = {')
    with pytest.raises(MeshError, match=r"node set 'layer': no node line along x through .*nearest node at"):
        dv.device_mesh(dv.load(path))
    with pytest.raises(dv.DeviceError, match=r"unknown device 'paddle': neither a \.toml file nor a shipped device"):
        dv.load("paddle")


def test_sofa_law_names_are_aliases(tmp_path):
    dev = dv.load(_device_with(tmp_path, 'law = "neo_hookean"', 'law = "large"', stl=False))
    assert dev.material.law == "corotational"
    dev = dv.load(_device_with(tmp_path, 'law = "neo_hookean"', 'law = "small"', stl=False))
    assert dev.material.law == "linear"


def test_tetrahedral_mesh_files_with_problems_are_refused(tmp_path):
    import meshio

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.0]]) * 0.01
    with pytest.raises(MeshError, match=r"nothing\.msh: mesh file not found"):
        read_tet_mesh(tmp_path / "nothing.msh")
    meshio.write(str(tmp_path / "hex.vtu"), meshio.Mesh(np.zeros((8, 3)), [("hexahedron", np.arange(8)[None])]))
    with pytest.raises(MeshError, match=r"hex\.vtu: unsupported volume cells \['hexahedron'\]"):
        read_tet_mesh(tmp_path / "hex.vtu")
    meshio.write(str(tmp_path / "tri.vtu"), meshio.Mesh(pts, [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(MeshError, match=r"tri\.vtu: no tetrahedra"):
        read_tet_mesh(tmp_path / "tri.vtu")
    meshio.write(str(tmp_path / "inv.vtu"), meshio.Mesh(pts, [("tetra", np.array([[0, 2, 1, 3]]))]))
    with pytest.raises(MeshError, match=r"1 element\(s\) inverted, first is element 0"):
        read_tet_mesh(tmp_path / "inv.vtu")
    meshio.write(str(tmp_path / "mm.vtu"), meshio.Mesh(pts * 1e3, [("tetra", np.array([[0, 1, 2, 3]]))]))
    with pytest.raises(MeshError, match=re.escape("mm.vtu: the mesh spans 10 m with units 1 m per file unit")):
        read_tet_mesh(tmp_path / "mm.vtu")
    mesh = read_tet_mesh(tmp_path / "mm.vtu", units=1e-3 * 1e-3)  # 10 mm -> 10 um: plausible, read
    assert mesh.n_nodes == 4  # node 4 belongs to no tetrahedron: dropped


@pytest.mark.parametrize("element", ["TET4", "TET10"])
def test_a_face_load_is_the_consistent_uniform_traction(element):
    """Its nodal shares integrate N_a over the face exactly: they sum to one, put the resultant at
    the face's centroid (first moments), and leave a TRI6 face's corner nodes without load."""
    L, b, h = 0.1, 0.01, 0.002
    mesh = fj.box_mesh((L, b, h), (10, 3, 2), element)
    mesh = fj.with_sets(mesh, node_sets={"clamped": np.flatnonzero(mesh.nodes[:, 0] < 1e-12)})
    model = fj.build_model(mesh, "linear", pads=(fj.FaceLoad("end", 0, L, (0.0, 0.0, -1.0)),))
    w = np.asarray(model.pad_weights[0])
    on = np.abs(mesh.nodes[:, 0] - L) < 1e-12
    assert np.isclose(w.sum(), 1.0) and np.all(w[~on] == 0.0)
    np.testing.assert_allclose(w @ mesh.nodes[:, 1:], [b / 2, h / 2], rtol=1e-12)
    corners = np.unique(mesh.cells[:, :4])
    if element == "TET10":
        assert np.abs(w[np.intersect1d(corners, np.flatnonzero(on))]).max() < 1e-15
    np.testing.assert_allclose(np.asarray(model.pad_dirs[0]), [0.0, 0.0, -1.0])
    with pytest.raises(MeshError, match=r"face load 'nowhere': no boundary face on the plane x = 0\.05 m"):
        fj.build_model(mesh, "linear", pads=(fj.FaceLoad("nowhere", 0, 0.05, (0.0, 0.0, 1.0)),))


def test_a_device_file_face_load_bends_the_paddle(tmp_path):
    """A [[pads]] entry with a face: the paddle's end face pushed down by 0.01 N in all."""
    path = _device_with(tmp_path, "[actuators.contact]",
                        '[[pads]]\nname = "end"\nface = { axis = "x", at = 0.07 }\ndirection = [0.0, 0.0, -1.0]\n\n'
                        "[actuators.contact]")
    dev = dv.load(path)
    assert isinstance(dev.pads[-1], fj.FaceLoad) and dev.pad_names[-1] == "end"
    model = dv.device_model(dev)
    f = np.zeros(3)
    f[2] = 0.01
    res, U = fj.solve_full(model, dv.device_params(model, dev, forces=f))
    assert bool(res.converged) and float(fj.effector_positions(model, U, "tip")[0, 2]) < 0.002 - 1e-3
    with pytest.raises(dv.DeviceError, match="is a face load, not a contact point"):
        dev.pad_position("end")


def test_a_prescribed_displacement_stretches_a_bar_exactly():
    """A bar clamped at x = 0 and held at x = L displaced by d along x (linear, nu = 0): the
    uniform strain is exact on any mesh, so the reaction is E A d / L and the strain energy
    E A d^2 / (2 L); a reduced model refuses the non-zero held dofs."""
    L, a, d, E = 0.1, 0.01, 1e-4, 2e6
    mesh = fj.box_mesh((L, a, a), (6, 2, 2), "TET10")
    x = mesh.nodes[:, 0]
    mesh = fj.with_sets(mesh, node_sets={"clamped": np.flatnonzero(x < 1e-12), "end": np.flatnonzero(x > L - 1e-12)})
    model = fj.build_model(mesh, "linear", prescribed={"end": (d, 0.0, 0.0)})
    p = fj.make_params(model, E=E, nu=0.0, density=1000.0)
    res, U = fj.solve_full(model, p)
    assert bool(res.converged)
    np.testing.assert_allclose(np.asarray(U)[:, 0], d * x / L, atol=1e-12 * d)
    reaction = float(jnp.sum(fj.internal_forces(model, U, p)[mesh.node_sets["end"], 0]))
    np.testing.assert_allclose(reaction, E * a * a * d / L, rtol=1e-9)
    np.testing.assert_allclose(float(fj.strain_energy(model, U, p)), E * a * a * d ** 2 / (2 * L), rtol=1e-9)
    with pytest.raises(ValueError, match="non-zero prescribed displacements"):
        rd.build_reduced(model, None, p)
    with pytest.raises(MeshError, match="prescribed displacement on 'tip', which is not a node set"):
        fj.build_model(mesh, "linear", prescribed={"tip": (d, 0.0, 0.0)})


def test_a_device_file_prescribes_a_displacement(tmp_path):
    path = _device_with(tmp_path, 'clamped = { plane = { axis = "x", at = 0.0 } }',
                        'clamped = { plane = { axis = "x", at = 0.0 } }\nend = { plane = { axis = "x", at = 0.07 } }'
                        '\n\n[prescribed]\nend = [0.0, 0.0, -0.002]')
    dev = dv.load(path)
    model = dv.device_model(dev)
    res, U = fj.solve_full(model, dv.device_params(model, dev))
    assert bool(res.converged)
    held = np.asarray(U)[model.static.mesh.node_sets["end"]]
    np.testing.assert_allclose(held, np.broadcast_to([0.0, 0.0, -0.002], held.shape), atol=1e-15)
    assert float(fj.effector_positions(model, U, "markers")[3, 2]) < 0.002 - 1e-4  # the arm follows its end
    bad = _device_with(tmp_path, "[reduced]\n", '[prescribed]\nnowhere = [0.0, 0.0, 1.0]\n\n[reduced]\n', stl=False)
    with pytest.raises(dv.DeviceError, match=r"paddle\.toml\.prescribed\.nowhere: not a node set"):
        dv.load(bad)
