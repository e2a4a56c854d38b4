"""Tetrahedral meshes: generation from an STL surface, named sets, quality checks, embedding.

Meshing method (trimesh reads the STL but does not tetrahedralise, and gmsh/tetgen are
GPL/AGPL): a *feature-aligned rectilinear voxel grid*. The grid lines along each axis are the
distinct vertex coordinates of the STL (so every face of an axis-aligned part lies on grid
planes), subdivided so no cell exceeds the requested size. A cell is solid when its centre
lies inside the surface (generalised winding number, robust to several shells such as a
chamber cavity). Each solid cell is split into six tetrahedra around its main diagonal (Kuhn
split, conforming across cells), and TET10 mid-edge nodes are the lattice points halfway
between grid lines. For axis-aligned geometry the mesh represents the STL exactly; curved
surfaces would be staircased (none of the devices here has one).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .element import ELEMENTS, TET10_EDGES, ElementType, barycentric_gradients, tet_shape


class MeshError(ValueError):
    """A mesh or named set that cannot be simulated; the message names the problem."""


@dataclass(frozen=True, eq=False)
class Mesh:
    """Static mesh data (numpy, SI units).

    nodes: (n_nodes, 3) reference positions [m].
    cells: (n_el, n_en) node indices, VTK ordering, positively oriented.
    element: "TET4" or "TET10".
    node_sets: name -> (k,) node indices (e.g. "clamped", "constraint_layer" ordered along it).
    face_sets: name -> (k, 3 or 6) boundary faces, oriented (e.g. "chamber" with normals
        pointing out of the cavity, into the solid).
    point_sets: name -> (k, 3) points embedded in the body [m] ("markers", "sensor").
    name: label used in messages and file names.
    """

    nodes: np.ndarray
    cells: np.ndarray
    element: str = "TET10"
    node_sets: dict = field(default_factory=dict)
    face_sets: dict = field(default_factory=dict)
    point_sets: dict = field(default_factory=dict)
    name: str = "mesh"

    @property
    def etype(self) -> ElementType:
        return ELEMENTS[self.element]

    @property
    def n_nodes(self) -> int:
        return self.nodes.shape[0]


# ---------------------------------------------------------------- STL from a voxel solid


def boxes_to_stl(x_lines, y_lines, z_lines, solid: np.ndarray, path: str | Path):
    """Write the boundary of a solid given as occupied cells of a rectilinear grid as an STL.

    x_lines etc.: increasing grid coordinates [m]; solid: bool (nx, ny, nz) cell occupancy.
    Every quad between a solid and a non-solid cell becomes two triangles, oriented outward
    from the solid (so enclosed cavities come out as inward-facing shells). Returns the
    trimesh.Trimesh written.
    """
    import trimesh

    lines = [np.asarray(x_lines, float), np.asarray(y_lines, float), np.asarray(z_lines, float)]
    occ = np.pad(solid.astype(bool), 1)
    verts, faces = [], []
    for axis in range(3):
        a, b = [ax for ax in range(3) if ax != axis]
        lo = np.take(occ, range(0, occ.shape[axis] - 1), axis=axis)
        hi = np.take(occ, range(1, occ.shape[axis]), axis=axis)
        for sign, mask in ((+1, lo & ~hi), (-1, hi & ~lo)):
            idx = np.argwhere(mask)  # index i along axis means plane lines[axis][i]
            for cell in idx:
                i = [cell[0] - 1, cell[1] - 1, cell[2] - 1]
                plane = i[axis] + 1
                ia, ib = i[a], i[b]
                quad = []
                for da, db in ((0, 0), (1, 0), (1, 1), (0, 1)):
                    p = [0.0, 0.0, 0.0]
                    p[axis] = lines[axis][plane]
                    p[a] = lines[a][ia + da]
                    p[b] = lines[b][ib + db]
                    quad.append(p)
                # (a, b, axis) is a cyclic permutation iff the (da, db) loop is CCW about +axis
                ccw = (a, b) in ((1, 2), (2, 0), (0, 1))
                if (sign > 0) != ccw:
                    quad = quad[::-1]
                base = len(verts)
                verts.extend(quad)
                faces.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]])
    mesh = trimesh.Trimesh(np.array(verts), np.array(faces), process=True)
    mesh.merge_vertices()
    mesh.export(str(path))
    return mesh


def load_surface(path: str | Path):
    """Read a closed surface with trimesh; MeshError if unreadable or not watertight."""
    import trimesh

    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: STL file not found")
    surf = trimesh.load(str(path), force="mesh", process=True)
    surf.merge_vertices()
    if len(surf.faces) == 0:
        raise MeshError(f"{path}: no triangles")
    if not surf.is_watertight:
        raise MeshError(f"{path}: surface is not closed (not watertight); cannot tell inside from outside")
    return surf


def winding_number(points: np.ndarray, triangles: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Generalised winding number of a closed oriented surface at points.

    points (n, 3), triangles (m, 3, 3). About 1 inside (per enclosing outward shell), 0 outside
    (solid-angle formula of Van Oosterom and Strackee).
    """
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None, None, :]
        r = triangles[None] - p  # (c, m, 3, 3)
        n = np.linalg.norm(r, axis=-1)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        na, nb, nc = n[..., 0], n[..., 1], n[..., 2]
        det = np.einsum("...i,...i", a, np.cross(b, c))
        den = (na * nb * nc + np.einsum("...i,...i", a, b) * nc
               + np.einsum("...i,...i", b, c) * na + np.einsum("...i,...i", c, a) * nb)
        out[s:s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out


def graded_subdivision(lo: float, hi: float, max_cell: float, min_cell: float | None = None,
                       growth: float = 2.0, at_lo: bool = True, at_hi: bool = True) -> np.ndarray:
    """Interior and end points of [lo, hi] (excluding lo) cut into cells <= max_cell [m].

    Uniform when min_cell is None; otherwise cells start at min_cell at the graded ends (at_lo,
    at_hi: where the interval meets a feature: a wall, a corner, a clamp) and grow by `growth`
    per cell up to max_cell -- geometric grading towards the corners, whose stress
    singularities (the finger chamber's re-entrant edges, the strip's clamped edge) slow
    uniform convergence to order ~1."""
    L = hi - lo
    n = max(1, int(np.ceil(L / max_cell - 1e-9)))
    ends = int(at_lo) + int(at_hi)
    if min_cell is None or ends == 0 or ends * min_cell >= L or min_cell >= L / n:
        return lo + L * np.arange(1, n + 1) / n
    side, h = [], min_cell
    while h < max_cell and ends * (sum(side) + h) <= L:
        side.append(h)
        h *= growth
    middle = L - ends * sum(side)
    n_mid = int(np.ceil(middle / max_cell - 1e-9)) if middle > 1e-12 * L else 0
    sizes = (side if at_lo else []) + ([middle / n_mid] * n_mid if n_mid else []) + (side[::-1] if at_hi else [])
    sizes = np.array(sizes)
    return lo + np.cumsum(sizes * (L / sizes.sum()))


def grid_lines_from_surface(surf, max_cell: tuple[float, float, float], min_cell: float | None = None,
                            growth: float = 2.0, grade_at: tuple | None = None, refine: int = 1) -> list[np.ndarray]:
    """Grid lines per axis: the STL's distinct vertex coordinates, each interval subdivided to
    max_cell [m] (graded from min_cell [m] at its ends when given; see graded_subdivision).
    grade_at: per axis, the coordinates [m] where cells start at min_cell (None: at every
    vertex coordinate, i.e. towards every wall). refine: every cell of that grid is then split
    into refine equal parts per axis -- a nested refinement (refine**3 x the cells, thin walls
    included), the sequence a convergence study needs.

    STL stores float32, so coordinates are snapped to 0.1 um before use (0.12 m would
    otherwise come back as 0.11999999731 m and named points on the faces would fall outside).
    """
    lines = []
    for axis in range(3):
        feats = np.unique(np.round(surf.vertices[:, axis].astype(float), 7))
        graded = feats if grade_at is None else np.asarray(grade_at[axis], float)
        is_graded = lambda x: bool(np.any(np.abs(graded - x) < 1e-7))
        pts = [feats[0]]
        for lo, hi in zip(feats[:-1], feats[1:]):
            pts.extend(graded_subdivision(lo, hi, max_cell[axis], min_cell, growth, is_graded(lo), is_graded(hi)))
        pts = np.array(pts)
        if refine > 1:
            step = np.diff(pts)[:, None] * (np.arange(refine) / refine)[None, :]
            pts = np.append((pts[:-1, None] + step).ravel(), pts[-1])
        lines.append(pts)
    return lines


def solid_cells(surf, lines) -> np.ndarray:
    """Occupancy (nx, ny, nz) of grid cells whose centre lies inside the surface."""
    centres = [0.5 * (l[1:] + l[:-1]) for l in lines]
    grid = np.stack(np.meshgrid(*centres, indexing="ij"), axis=-1).reshape(-1, 3)
    wn = winding_number(grid, np.asarray(surf.triangles, float))
    return (wn > 0.5).reshape([len(c) for c in centres])


# Kuhn split: six tetrahedra along the 000 -> 111 diagonal, one per ordering of the axes.
_KUHN = []
for perm in itertools.permutations(range(3)):
    path = [np.zeros(3, int)]
    for ax in perm:
        step = path[-1].copy()
        step[ax] = 1
        path.append(step)
    _KUHN.append(np.array(path))
_KUHN = np.array(_KUHN)  # (6, 4, 3) corner offsets in {0,1}


def tets_from_cells(lines, solid: np.ndarray, element: str = "TET10"):
    """Conforming TET4/TET10 mesh of the solid cells of a rectilinear grid.

    Returns nodes (n, 3) [m], cells (n_el, n_en) and the lattice index (n, 3) of each node on
    the doubled grid (lattice coordinate 2i is grid line i, odd ones are midpoints).
    """
    fine = []
    for l in lines:
        f = np.empty(2 * len(l) - 1)
        f[0::2] = l
        f[1::2] = 0.5 * (l[1:] + l[:-1])
        fine.append(f)
    shape = [len(f) for f in fine]
    cells_ijk = np.argwhere(solid)
    corners = 2 * (cells_ijk[:, None, None, :] + _KUHN[None])  # (n_cells, 6, 4, 3) lattice
    corners = corners.reshape(-1, 4, 3)
    if element == "TET10":
        mids = np.stack([(corners[:, i] + corners[:, j]) // 2 for i, j in TET10_EDGES], axis=1)
        lattice_cells = np.concatenate([corners, mids], axis=1)
    elif element == "TET4":
        lattice_cells = corners
    else:
        raise MeshError(f"unknown element {element!r}; use 'TET4' or 'TET10'")
    flat = np.ravel_multi_index(lattice_cells.reshape(-1, 3).T, shape)
    used, inverse = np.unique(flat, return_inverse=True)
    cells = inverse.reshape(lattice_cells.shape[:2])
    lattice = np.stack(np.unravel_index(used, shape), axis=1)
    nodes = np.stack([fine[a][lattice[:, a]] for a in range(3)], axis=1)
    # orient every tetrahedron positively (swap two corners and the matching edge nodes)
    _, vol = barycentric_gradients(nodes[cells[:, :4]])
    neg = vol < 0
    cells[neg] = _swap_corners_12(cells[neg], element)
    return nodes, cells, lattice


def _swap_corners_12(cells: np.ndarray, element: str) -> np.ndarray:
    out = cells.copy()
    out[:, [1, 2]] = cells[:, [2, 1]]
    if element == "TET10":
        # edges (0,1)<->(0,2), (1,3)<->(2,3); (1,2) and (0,3) map to themselves
        out[:, [4, 6]] = cells[:, [6, 4]]
        out[:, [8, 9]] = cells[:, [9, 8]]
    return out


def mesh_from_stl(path, max_cell, element="TET10", name=None, min_cell: float | None = None,
                  growth: float = 2.0, grade_at: tuple | None = None, refine: int = 1) -> tuple[Mesh, list, np.ndarray]:
    """Mesh an STL (see module docstring); min_cell/growth/grade_at grade the grid towards
    features, refine splits every cell (see grid_lines_from_surface).
    Returns the Mesh (no named sets yet), the grid lines and the solid-cell occupancy, which
    device builders use to find cavities."""
    surf = load_surface(path)
    lines = grid_lines_from_surface(surf, max_cell, min_cell, growth, grade_at, refine)
    solid = solid_cells(surf, lines)
    if not solid.any():
        raise MeshError(f"{path}: no grid cell lies inside the surface (check orientation/units)")
    nodes, cells, _ = tets_from_cells(lines, solid, element)
    return Mesh(nodes, cells, element, name=name or Path(path).stem), lines, solid


# ---------------------------------------------------------------- meshes from other tools

MESHIO_TETS = {"tetra": "TET4", "tetra10": "TET10"}
MAX_EXTENT_M = 5.0  # [m] a soft robot larger than this means the file's units were misread


def read_tet_mesh(path, units: float = 1.0, name: str | None = None) -> Mesh:
    """A tetrahedral mesh (TET4 or TET10) from any format meshio reads (gmsh .msh, .vtu/.vtk as
    SOFA scenes use, ...); units: metres per file unit (1e-3 for a mesh in mm). Surface and line
    cells (a gmsh file's physical groups) are ignored; nodes no tetrahedron uses are dropped.
    MeshError for a missing or unreadable file, no or mixed tetrahedra, other volume cells
    (hexahedra, wedges, pyramids are not supported), an implausible size (units), or a mesh that
    check_mesh rejects (inverted elements: the message names the first)."""
    import meshio

    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: mesh file not found")
    try:
        m = meshio.read(str(path), file_format="gmsh" if path.suffix == ".msh" else None)
    except Exception as err:  # meshio raises its own ReadError, KeyError, ValueError by format
        raise MeshError(f"{path}: meshio cannot read it: {err}") from None
    kinds = {c.type for c in m.cells}
    tets = kinds & set(MESHIO_TETS)
    other_volume = kinds & {"hexahedron", "hexahedron20", "hexahedron27", "wedge", "wedge15", "pyramid", "pyramid13",
                            "tetra4", "tetra14", "tetra15", "tetra20"}
    if other_volume:
        raise MeshError(f"{path}: unsupported volume cells {sorted(other_volume)}; fem_jax needs TET4 (tetra) or "
                        "TET10 (tetra10) elements")
    if len(tets) != 1:
        raise MeshError(f"{path}: {'no tetrahedra' if not tets else 'both tetra and tetra10 cells'} "
                        f"(cell types {sorted(kinds)}); need one of TET4 or TET10")
    kind = tets.pop()
    cells = np.concatenate([c.data for c in m.cells if c.type == kind]).astype(int)
    used, cells = np.unique(cells, return_inverse=True)
    nodes = np.asarray(m.points, float)[used, :3] * units
    extent = float(np.ptp(nodes, axis=0).max())
    if not 0 < extent <= MAX_EXTENT_M:
        raise MeshError(f"{path}: the mesh spans {extent:g} m with units {units:g} m per file unit; "
                        "check the device file's mesh.units")
    element = MESHIO_TETS[kind]
    mesh = Mesh(nodes, cells.reshape(-1, ELEMENTS[element].n_nodes), element, name=name or path.stem)
    check_mesh(mesh)
    return mesh


def write_tet_mesh(mesh: Mesh, path) -> Path:
    """Write the mesh's nodes [m] and cells with meshio (format from the suffix; .msh is gmsh's,
    which meshio would otherwise take for ANSYS's)."""
    import meshio

    path = Path(path)
    cells = [({"TET4": "tetra", "TET10": "tetra10"}[mesh.element], mesh.cells)]
    meshio.write(str(path), meshio.Mesh(mesh.nodes, cells), file_format="gmsh" if path.suffix == ".msh" else None)
    return path


# ---------------------------------------------------------------- boundary faces

# local corner triples of the four tetrahedron faces, each with the opposite corner
_TET_FACES = np.array([[1, 2, 3, 0], [0, 2, 3, 1], [0, 1, 3, 2], [0, 1, 2, 3]])
_EDGE_LOCAL = {tuple(sorted(e)): 4 + k for k, e in enumerate(TET10_EDGES)}


def boundary_faces(mesh: Mesh) -> np.ndarray:
    """Boundary faces (n_f, 3 or 6) with outward normals (TRI6 for TET10 meshes)."""
    cells = mesh.cells
    tri = cells[:, _TET_FACES[:, :3]].reshape(-1, 3)
    key = np.sort(tri, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    on_boundary = counts[inv.ravel()] == 1
    el = np.repeat(np.arange(len(cells)), 4)[on_boundary]
    loc = np.tile(np.arange(4), len(cells))[on_boundary]
    faces = []
    for e, f in zip(el, loc):
        a, b, c, opp = _TET_FACES[f]
        x = mesh.nodes[cells[e, [a, b, c, opp]]]
        n = np.cross(x[1] - x[0], x[2] - x[0])
        if np.dot(n, x[3] - x[0]) > 0:  # normal points into the element: flip
            b, c = c, b
        row = [a, b, c]
        if mesh.element == "TET10":
            row += [_EDGE_LOCAL[tuple(sorted(p))] for p in ((a, b), (b, c), (a, c))]
        faces.append(cells[e, row])
    return np.array(faces, dtype=int).reshape(-1, 6 if mesh.element == "TET10" else 3)


def face_centroids_normals(nodes: np.ndarray, faces: np.ndarray):
    """Centroids (n, 3), unit normals (n, 3) and areas (n,) of (straight-sided) faces."""
    x = nodes[faces[:, :3]]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    return x.mean(axis=1), n / (2 * area[:, None]), area


# ---------------------------------------------------------------- checks


def _check_mid_edge_nodes(mesh: Mesh, corners, where: str, tol: float) -> None:
    """TET10: each mid-edge node within tol x its edge's length of the edge's midpoint. This mesh
    builder puts them exactly there; a curved-edge mesh from elsewhere may move them a little, but
    far off the edge the quadratic map folds (negative Jacobian inside the element)."""
    a, b = TET10_EDGES[:, 0], TET10_EDGES[:, 1]
    mid = 0.5 * (corners[:, a] + corners[:, b])  # (n_el, 6, 3), edges in VTK order
    length = np.linalg.norm(corners[:, b] - corners[:, a], axis=-1)
    off = np.linalg.norm(mesh.nodes[mesh.cells[:, 4:]] - mid, axis=-1) / length
    el, k = np.unravel_index(np.argmax(off), off.shape)
    if off[el, k] > tol:
        raise MeshError(f"{where}: TET10 mid-edge node {mesh.cells[el, 4 + k]} of element {el} lies "
                        f"{off[el, k]:.2f} edge lengths from its edge's midpoint (allowed {tol:g})")


def check_mesh(mesh: Mesh, rel_volume_tol: float = 1e-9, mid_edge_tol: float = 0.25) -> dict:
    """Validate a mesh and its named sets; raise MeshError naming the first problem.

    Checks: non-finite coordinates, inverted or degenerate elements, TET10 mid-edge nodes off
    their edges (more than mid_edge_tol of the edge length from its midpoint), unreferenced nodes, node sets out of range,
    every face set referencing boundary nodes, closed chamber surface (each edge shared by
    exactly two faces), embedded points inside the mesh. Returns quality figures: element
    count, minimum/median scaled volume (volume / mean-edge^3, 1/(6*sqrt 2) ~ 0.118 for a
    regular tetrahedron) and the largest edge aspect ratio.
    """
    where = f"mesh {mesh.name!r}"
    finite = np.all(np.isfinite(mesh.nodes), axis=1)
    if not finite.all():
        raise MeshError(f"{where}: {np.count_nonzero(~finite)} node(s) with NaN or infinite coordinates, "
                        f"first is node {np.flatnonzero(~finite)[0]}")
    if mesh.cells.min() < 0 or mesh.cells.max() >= mesh.n_nodes:
        raise MeshError(f"{where}: cells reference node indices outside 0..{mesh.n_nodes - 1}")
    corners = mesh.nodes[mesh.cells[:, :4]]
    vol = np.linalg.det(corners[:, 1:] - corners[:, :1]) / 6.0  # no inverse: may be singular
    edges = np.linalg.norm(corners[:, [1, 2, 3, 2, 3, 3]] - corners[:, [0, 0, 0, 1, 1, 2]], axis=-1)
    scaled = vol / edges.mean(axis=1) ** 3
    bad = np.flatnonzero(scaled <= rel_volume_tol)
    if bad.size:
        kind = "inverted" if vol[bad[0]] < 0 else "degenerate (zero volume)"
        raise MeshError(f"{where}: {bad.size} element(s) {kind}, first is element {bad[0]}")
    if mesh.cells.shape[1] == 10:
        _check_mid_edge_nodes(mesh, corners, where, mid_edge_tol)
    referenced = np.zeros(mesh.n_nodes, bool)
    referenced[mesh.cells.ravel()] = True
    if not referenced.all():
        raise MeshError(f"{where}: {np.count_nonzero(~referenced)} unreferenced node(s), "
                        f"first is node {np.flatnonzero(~referenced)[0]}")
    for name, idx in mesh.node_sets.items():
        idx = np.asarray(idx)
        if idx.size == 0:
            raise MeshError(f"{where}: node set {name!r} is empty")
        if idx.min() < 0 or idx.max() >= mesh.n_nodes:
            raise MeshError(f"{where}: node set {name!r} has indices outside the mesh")
    for name, faces in mesh.face_sets.items():
        if len(faces) == 0:
            raise MeshError(f"{where}: face set {name!r} is empty")
        if name == "chamber":
            check_closed(faces, f"{where}: chamber surface", symmetry_planes(mesh))
    for name, pts in mesh.point_sets.items():
        embed_points(mesh, pts, set_name=name)
    return {
        "elements": int(len(mesh.cells)),
        "nodes": int(mesh.n_nodes),
        "min_scaled_volume": float(scaled.min()),
        "median_scaled_volume": float(np.median(scaled)),
        "max_edge_aspect": float((edges.max(axis=1) / edges.min(axis=1)).max()),
    }


SYMMETRY_SETS = ("fixed_x", "fixed_y", "fixed_z")  # node sets with one displacement component fixed


def symmetry_planes(mesh: Mesh, tol: float = 1e-9) -> list[np.ndarray]:
    """Node masks (n_nodes,) of the symmetry planes through the origin: nodes of set fixed_x on
    x = 0, fixed_y on y = 0, fixed_z on z = 0 (their normal displacement is held at zero)."""
    planes = []
    for axis, name in enumerate(SYMMETRY_SETS):
        if name in mesh.node_sets:
            mask = np.zeros(mesh.n_nodes, bool)
            idx = np.asarray(mesh.node_sets[name])
            mask[idx[np.abs(mesh.nodes[idx, axis]) < tol]] = True
            planes.append(mask)
    return planes


def check_closed(faces: np.ndarray, what: str = "surface", planes: list | None = None):
    """MeshError unless every corner edge is shared by exactly two faces with opposite sense.

    An edge with one face is allowed when both its nodes lie on one of `planes` (node masks
    from `symmetry_planes`): the surface is then closed by its mirror image, and the part of
    the enclosed volume's boundary in that plane contributes x . n = 0, so the chamber
    volume (1/3) int x . n dA stays exact."""
    tri = faces[:, :3]
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    edges, counts = np.unique(undirected, axis=0, return_counts=True)
    on_plane = np.zeros(len(edges), bool)
    for mask in planes or []:
        on_plane |= mask[edges[:, 0]] & mask[edges[:, 1]]
    bad = (counts > 2) | ((counts == 1) & ~on_plane)
    if bad.any():
        raise MeshError(f"{what} is not closed: {np.count_nonzero(bad)} edge(s) not shared "
                        f"by exactly two faces (a chamber must enclose a volume, or end on a symmetry plane)")
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    if (dcounts != 1).any():
        raise MeshError(f"{what} is not consistently oriented")


# ---------------------------------------------------------------- embedding


@dataclass(frozen=True)
class Embedding:
    """Points embedded in a mesh by the element's own shape functions (SOFA: BarycentricMapping).

    element (k,) containing element, N (k, n_en) shape-function values, dNdX (k, n_en, 3) [1/m].
    """

    element: np.ndarray
    N: np.ndarray
    dNdX: np.ndarray


def embed_points(mesh: Mesh, points: np.ndarray, set_name: str = "points", tol: float = 1e-9) -> Embedding:
    """Locate points (k, 3) [m] in the mesh; MeshError naming any point outside it."""
    points = np.asarray(points, float).reshape(-1, 3)
    dL, _ = barycentric_gradients(mesh.nodes[mesh.cells[:, :4]])
    x0 = mesh.nodes[mesh.cells[:, 0]]
    elem, Ls = [], []
    for k, p in enumerate(points):
        rel = p[None, :] - x0
        L123 = np.einsum("eij,ej->ei", dL[:, 1:, :], rel)
        L = np.concatenate([1 - L123.sum(axis=1, keepdims=True), L123], axis=1)
        score = L.min(axis=1)
        e = int(np.argmax(score))
        if score[e] < -tol:
            raise MeshError(f"mesh {mesh.name!r}: point {k} of set {set_name!r} at "
                            f"{np.round(p * 1e3, 3).tolist()} mm lies outside the mesh")
        elem.append(e)
        Ls.append(np.clip(L[e], 0.0, 1.0))
    elem = np.array(elem, dtype=int)
    Ls = np.array(Ls)
    N, dN_dL = tet_shape(Ls, mesh.etype.n_nodes)
    dNdX = np.einsum("kaj,kjd->kad", dN_dL, dL[elem])
    return Embedding(elem, N, dNdX)


def with_sets(mesh: Mesh, **kwargs) -> Mesh:
    """A copy of the mesh with named sets added (node_sets=..., face_sets=..., point_sets=...)."""
    updates = {k: {**getattr(mesh, k), **v} for k, v in kwargs.items()}
    return replace(mesh, **updates)


def box_mesh(size, cells, element="TET10", name="box") -> Mesh:
    """Structured mesh of the box [0, Lx] x [0, Ly] x [0, Lz] (size [m]) with cells (nx, ny, nz)."""
    lines = [np.linspace(0.0, s, n + 1) for s, n in zip(size, cells)]
    nodes, tets, _ = tets_from_cells(lines, np.ones(tuple(cells), bool), element)
    return Mesh(nodes, tets, element, name=name)
