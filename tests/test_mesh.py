"""Mesh generation from STL, named sets and the checks' error messages."""
import numpy as np
import pytest

import fem_jax as fj
from fem_jax import devices as dv
from fem_jax import parametric as pm
from fem_jax.mesh import MeshError, boxes_to_stl, check_closed, mesh_from_stl
from fem_jax.element import barycentric_gradients


def _volume(mesh):
    return barycentric_gradients(mesh.nodes[mesh.cells[:, :4]])[1].sum()


def test_strip_stl_mesh_volume_and_sets(tmp_path):
    g = pm.StripGeometry()
    mesh = dv.device_mesh(dv.load(pm.write_strip_device(g, tmp_path)))
    assert np.isclose(_volume(mesh), g.length * g.width * g.thickness, rtol=1e-9)
    q = fj.check_mesh(mesh)
    assert q["min_scaled_volume"] > 0.005  # 1 x 10 x 2 mm cells at the clamp: 0.0088 (degenerate: 0)
    assert np.allclose(mesh.nodes[mesh.node_sets["clamped"], 0], 0.0)
    assert len(mesh.point_sets["markers"]) == 11 and (mesh.point_sets["markers"][:8, 0] <= g.sensor_length + 1e-12).all()


def test_finger_chamber_is_closed_and_has_the_cavity_volume(tmp_path):
    g = pm.FingerGeometry()
    mesh = dv.device_mesh(dv.load(pm.write_finger_device(g, tmp_path)), max_cell=(0.012, 0.009, 0.0105))
    check_closed(mesh.face_sets["chamber"], "chamber")
    model = fj.build_model(mesh, "linear", constraint_EA=g.layer_EA)
    cavity = (g.length - 2 * g.end_wall) * (g.width - 2 * g.side_wall) * (g.height - g.roof - g.base_thickness)
    assert np.isclose(float(model.chamber_v0), cavity, rtol=1e-9)  # normals out of the cavity
    xs, ys, zs, solid = g.occupancy()
    cell_vol = np.einsum("i,j,k->ijk", np.diff(xs), np.diff(ys), np.diff(zs))
    assert np.isclose(_volume(mesh), cell_vol[solid].sum(), rtol=1e-9)
    layer = mesh.nodes[mesh.node_sets["constraint_layer"]]
    assert np.all(np.diff(layer[:, 0]) > 0) and np.allclose(layer[:, 2], 0.0)


def test_inverted_element_is_reported():
    mesh = fj.box_mesh((1.0, 1.0, 1.0), (1, 1, 1), "TET4")
    cells = mesh.cells.copy()
    cells[0, [1, 2]] = cells[0, [2, 1]]
    with pytest.raises(MeshError, match="inverted"):
        fj.check_mesh(fj.Mesh(mesh.nodes, cells, "TET4"))


def test_degenerate_element_is_reported():
    mesh = fj.box_mesh((1.0, 1.0, 1.0), (1, 1, 1), "TET4")
    nodes = mesh.nodes.copy()
    c = mesh.cells[0]
    nodes[c[3]] = nodes[c[0]] + 0.5 * (nodes[c[1]] - nodes[c[0]]) + 0.5 * (nodes[c[2]] - nodes[c[0]])
    with pytest.raises(MeshError, match="degenerate|inverted"):
        fj.check_mesh(fj.Mesh(nodes, mesh.cells, "TET4"))


def test_unreferenced_node_is_reported():
    mesh = fj.box_mesh((1.0, 1.0, 1.0), (1, 1, 1), "TET4")
    with pytest.raises(MeshError, match="unreferenced"):
        fj.check_mesh(fj.Mesh(np.vstack([mesh.nodes, [[5.0, 5.0, 5.0]]]), mesh.cells, "TET4"))


def test_open_chamber_is_reported():
    mesh = fj.box_mesh((1.0, 1.0, 1.0), (2, 2, 2), "TET10")
    faces = fj.boundary_faces(mesh)
    with pytest.raises(MeshError, match="not closed"):
        fj.check_mesh(fj.with_sets(mesh, face_sets={"chamber": faces[1:]}))
    fj.check_mesh(fj.with_sets(mesh, face_sets={"chamber": faces}))  # the whole boundary is closed


def test_point_outside_is_reported_by_set_name():
    mesh = fj.with_sets(fj.box_mesh((1.0, 1.0, 1.0), (1, 1, 1)), point_sets={"markers": [[0.5, 0.5, 0.5], [0.5, 0.5, 1.2]]})
    with pytest.raises(MeshError, match="point 1 of set 'markers'"):
        fj.check_mesh(mesh)


def test_open_stl_is_rejected(tmp_path):
    import trimesh
    box = trimesh.creation.box((1, 1, 1))
    box.update_faces(np.arange(len(box.faces) - 1))
    box.export(tmp_path / "open.stl")
    with pytest.raises(MeshError, match="not watertight"):
        mesh_from_stl(tmp_path / "open.stl", (0.5, 0.5, 0.5))


def test_embedding_reproduces_quadratic_fields():
    # TET10 shape functions interpolate any quadratic field exactly, so embedded positions of
    # a quadratically deformed mesh are exact
    mesh = fj.box_mesh((2.0, 1.0, 1.0), (2, 1, 1), "TET10")
    pts = np.random.default_rng(0).uniform([0, 0, 0], [2, 1, 1], (15, 3))
    emb = fj.embed_points(mesh, pts)
    field = lambda X: np.stack([X[:, 0] ** 2, X[:, 0] * X[:, 1], X[:, 2] ** 2 - X[:, 1]], 1)
    interp = np.einsum("ka,kai->ki", emb.N, field(mesh.nodes)[mesh.cells[emb.element]])
    np.testing.assert_allclose(interp, field(pts), atol=1e-12)


def test_graded_subdivision_refines_towards_both_ends():
    from fem_jax.mesh import graded_subdivision
    pts = np.concatenate([[0.0], graded_subdivision(0.0, 0.081, 0.010, 0.0012, 2.0)])
    h = np.diff(pts)
    assert np.isclose(pts[-1], 0.081) and np.all(h > 0)
    assert h.max() <= 0.010 + 1e-12
    assert np.isclose(h[0], h[-1]) and h[0] < 0.0015  # ~min_cell at both features
    assert np.allclose(h[1:4] / h[:3], 2.0)  # geometric growth away from the features
    uniform = graded_subdivision(0.0, 0.081, 0.010)
    assert np.allclose(np.diff(np.concatenate([[0.0], uniform])), 0.081 / 9)


def test_graded_subdivision_one_sided():
    from fem_jax.mesh import graded_subdivision
    pts = np.concatenate([[0.0], graded_subdivision(0.0, 0.120, 0.006, 0.001, 2.0, at_lo=True, at_hi=False)])
    h = np.diff(pts)
    assert np.isclose(pts[-1], 0.120) and h.max() <= 0.006 + 1e-12
    assert h[0] < 0.0011 and np.allclose(h[1:3] / h[:2], 2.0)  # fine at the graded end only
    assert np.allclose(h[3:], h[-1])  # uniform beyond the grading, up to the far end


def test_strip_mesh_is_graded_towards_the_clamp():
    mesh = dv.device_mesh(dv.load("strip"), max_cell=(0.006, 0.010, 0.002), min_cell=0.001)
    x = np.unique(np.round(mesh.nodes[:, 0], 9))
    h = np.diff(x)  # TET10 nodes: two spacings per cell
    assert h[0] < 0.6e-3 and h[-1] > 2.5e-3
    assert np.isclose(x[-1], 0.120) and np.unique(np.round(mesh.nodes[:, 2], 9)).size == 3  # one layer


def test_refine_splits_every_cell_and_keeps_the_body(tmp_path):
    """A nested refinement: every line of the coarse grid stays, each cell becomes refine**3
    cells (thin walls included), and the body's volume and cavity are unchanged."""
    from fem_jax.mesh import grid_lines_from_surface, load_surface

    g = pm.BellowsFingerGeometry()
    dev = dv.load(pm.write_finger_device(g, tmp_path, "bellows", max_cell=pm.BELLOWS_MAX_CELL))
    surf = load_surface(dev.mesh["surface"])
    coarse = grid_lines_from_surface(surf, pm.BELLOWS_MAX_CELL)
    fine = grid_lines_from_surface(surf, pm.BELLOWS_MAX_CELL, refine=3)
    for c, f in zip(coarse, fine):
        assert len(f) - 1 == 3 * (len(c) - 1)
        assert np.allclose(f[::3], c)
        assert np.allclose(np.diff(f).reshape(-1, 3), np.diff(c)[:, None] / 3)
    box = dv.load(pm.write_finger_device(pm.FingerGeometry(), tmp_path, "box", max_cell=(0.1, 0.1, 0.1)))
    meshes = [dv.device_mesh(box, refine=k) for k in (1, 2)]
    assert len(meshes[1].cells) == 8 * len(meshes[0].cells)
    assert np.isclose(_volume(meshes[1]), _volume(meshes[0]), rtol=1e-12)
    v0 = [float(fj.build_model(m, "linear", constraint_EA=2e4).chamber_v0) for m in meshes]
    assert np.isclose(v0[0], v0[1], rtol=1e-12)


def test_bellows_finger_body_chambers_and_channel(tmp_path):
    """The bellows STL is the boxes it is built from: solid volume, one cavity (the chambers
    joined by the feed channel) of the designed volume, open gaps between the chambers."""
    g = pm.BellowsFingerGeometry()
    mesh = dv.device_mesh(dv.load(pm.write_finger_device(g, tmp_path, "bellows", max_cell=pm.BELLOWS_MAX_CELL)))
    xs, ys, zs, solid = g.occupancy()
    cell_vol = np.einsum("i,j,k->ijk", np.diff(xs), np.diff(ys), np.diff(zs))
    assert np.isclose(_volume(mesh), cell_vol[solid].sum(), rtol=1e-9)
    chamber_h = g.height - g.roof - (g.spine - g.channel_cover - g.channel_height)
    n, c = g.n_chambers, g.chamber_length
    chambers = n * (c - 2 * g.end_wall) * (g.width - 2 * g.side_wall) * chamber_h
    # the channel's length outside the chambers: through each gap and the two walls beside it
    channel = (n - 1) * (g.gap + 2 * g.end_wall) * g.channel_width * g.channel_height
    check_closed(mesh.face_sets["chamber"], "chamber")
    model = fj.build_model(mesh, "linear", constraint_EA=g.layer_EA)
    assert np.isclose(float(model.chamber_v0), chambers + channel, rtol=1e-9)
    total = g.length * g.width * g.height
    gaps = sum(hi - lo for lo, hi in g.gaps()) * g.width * (g.height - g.spine)
    assert np.isclose(_volume(mesh), total - gaps - chambers - channel, rtol=1e-9)
    assert len(g.gaps()) == n - 1 and all(np.isclose(hi - lo, g.gap) for lo, hi in g.gaps())


def test_layer_bars_of_a_line_and_of_a_strip():
    """One node line is one chain carrying the whole EA; a strip's lines share it by their
    tributary widths (trapezoid rule, summing to 1); a set that is neither is refused."""
    from fem_jax.model import layer_bars

    x = np.array([0.0, 0.01, 0.02, 0.03])
    line = np.stack([x, np.full(4, 0.01), np.zeros(4)], 1)
    bars, share = layer_bars(line[[2, 0, 3, 1]], np.arange(4))  # any order: chained along x
    assert bars.tolist() == [[1, 3], [3, 0], [0, 2]] and np.allclose(share, 1.0)
    ys = np.array([0.006, 0.008, 0.010, 0.014])  # uneven spacing across the strip
    strip = np.array([[xi, yi, 0.0] for yi in ys for xi in x])
    bars, share = layer_bars(strip, np.arange(len(strip)))
    assert len(bars) == 4 * 3
    assert np.allclose(strip[bars[:, 0], 1], strip[bars[:, 1], 1])  # every segment runs along x
    assert np.allclose(strip[bars[:, 1], 0] - strip[bars[:, 0], 0], 0.01)
    by_line = {round(y, 6): s for y, s in zip(strip[bars[:, 0], 1], share)}
    assert np.allclose([by_line[round(y, 6)] for y in ys], np.array([1.0, 2.0, 3.0, 2.0]) / 8)
    bent = strip.copy()
    bent[:, 2] = bent[:, 1] ** 2  # not flat
    with pytest.raises(ValueError, match="flat strip"):
        layer_bars(bent, np.arange(len(bent)))


def test_layer_bars_group_nodes_within_the_tolerance():
    """Coordinates a round-off apart (a mesh from another tool) are one line, not several."""
    from fem_jax.model import layer_bars

    x = np.linspace(0.0, 0.03, 7)
    line = np.stack([x, 0.01 + np.array([0, 4e-10, -3e-10, 6e-10, 0, -6e-10, 1e-10]), np.zeros(7)], 1)
    bars, share = layer_bars(line, np.arange(7))
    assert bars.tolist() == [[i, i + 1] for i in range(6)] and np.allclose(share, 1.0)
