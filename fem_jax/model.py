"""The quasi-static FEM model: parameters, total potential energy, residual, tangent, effectors.

Equilibrium is the stationary point of the total potential energy of the free nodal
displacements u (n_free,) [m]:

    Pi(u) = s [ sum_e int psi(F) dV  -  p (V_chamber(u) - V0) ]   (body and chamber pressure)
          + sum_b EA_b / (2 l0) (l_b - l0)^2                    (constraint-layer segments)
          - sum_k f_k d_k . (w_k u)  -  rho g . (m u)            (pad forces, gravity)

so the residual r = dPi/du and the tangent K = d^2Pi/du^2 come from automatic differentiation
and K is symmetric (the follower pressure on a *closed* chamber is conservative: its load is
p dV/dx, integrated with the faces' own shape functions). s is the global force/stiffness
scale factor: it multiplies the body stiffness and the pressure together (as the paper's
factor 1.5 did), so pressure-only shapes do not depend on it but the force needed for a given
shape does.

Pieces and their SOFA counterparts: TetrahedronFEMForceField (body), SurfacePressureActuator
(chamber, H row = dV/dq), ForcePointActuator (pads; a dead load along a fixed world direction,
spread over a small pad because a true point load on a continuum is singular), FixedConstraint
(clamped nodes eliminated from u), the finger's constraint layer as chains of stiff axial
segments (a penalty form of SOFA's fixed-length cable; its length error is reported, not
assumed; a strip of such chains across the layer's width, since a single line of nodes
constrains less and less as the mesh is refined), PositionEffector and orientation readouts over BarycentricMapping (embedded points).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .element import TRI_QUAD_POINTS, TRI_QUAD_WEIGHTS, element_geometry, tet_shape, tri_shape
from .materials import (STIFFENING, check_material, energy_density, first_piola, material_tangent,
                        neo_hookean_tangent_terms)
from .mesh import SYMMETRY_SETS, Mesh, MeshError, boundary_faces, check_mesh, embed_points, face_centroids_normals


class Params(NamedTuple):
    """Differentiable parameters and loads (a pytree; every leaf may be traced).

    E: Young's modulus [Pa]; nu: Poisson ratio [-]; scale: force/stiffness scale factor [-];
    pressure: chamber pressure [Pa]; forces: (n_pads,) pad force magnitudes along each pad's
    direction [N]; gravity: (3,) gravitational acceleration [m/s^2] (zero = off);
    density: mass density [kg/m^3]; stiffening: C20 / C10 [-] of the higher-order term
    `materials.STIFFENING` added to the body's law (None: absent, and nothing computed).
    """

    E: jax.Array
    nu: jax.Array
    scale: jax.Array
    pressure: jax.Array
    forces: jax.Array
    gravity: jax.Array
    density: jax.Array
    stiffening: jax.Array | None = None


def make_params(model: "Model", E, nu, density, scale=1.0, pressure=0.0, forces=None,
                gravity=(0.0, 0.0, 0.0), stiffening=None) -> Params:
    """Params in float arrays: E [Pa], nu [-], density [kg/m^3] (no defaults: a material is
    stated, never assumed; devices.device_params takes a device file's), scale [-], pressure
    [Pa], forces (n_pads,) [N] (default zeros), gravity (3,) [m/s^2], stiffening [-] (default
    None: the law alone)."""
    n = len(model.static.pad_names)
    forces = jnp.zeros(n) if forces is None else jnp.asarray(forces, dtype=float)
    if forces.shape != (n,):
        raise ValueError(f"forces must have shape ({n},) for pads {model.static.pad_names}, got {forces.shape}")
    f = lambda v: jnp.asarray(v, dtype=float)
    return Params(f(E), f(nu), f(scale), f(pressure), forces, f(gravity), f(density),
                  None if stiffening is None else f(stiffening))


def body_laws(material, params: Params) -> tuple:
    """((law, weight), ...): the strain-energy terms of the body, its law at weight 1 and, when
    params.stiffening is set, `materials.STIFFENING` at that weight (the scale factor multiplies
    them all). Decided at trace time, so an absent term costs nothing."""
    laws = ((material, 1.0),)
    return laws if params.stiffening is None else laws + ((STIFFENING, params.stiffening),)


@dataclass(frozen=True)
class Pad:
    """A contact pad: where a force is applied and along which fixed world direction.

    centre (3,) [m] a point on the surface; normal (3,) outward normal of the surface it sits
    on (selects the faces); radius [m]; direction (3,) unit force direction (default: -normal,
    i.e. pushing into the body along the reference normal).
    """

    name: str
    centre: tuple
    normal: tuple
    radius: float = 2e-3
    direction: tuple | None = None


@dataclass(frozen=True)
class FaceLoad:
    """A uniform traction on every boundary face lying on the plane x_axis = at [m] (axis 0, 1,
    2): its force magnitude in Params.forces [N] is the traction's resultant, along the fixed
    unit world direction (3,). Nodal shares are the consistent loads int N_a dA / A, exact on
    straight faces (TRI6: the corner nodes get none, each mid-edge node a third of its face's);
    a very wide Pad only approximates them."""

    name: str
    axis: int
    at: float
    direction: tuple


@dataclass(frozen=True, eq=False)
class ModelStatic:
    """Host-side, hashable-by-identity data: what jit specialises on (one compile per mesh)."""

    mesh: Mesh
    material: object  # a name in materials.MATERIALS or a MaterialLaw object
    n_free: int
    indptr: np.ndarray
    indices: np.ndarray
    pad_names: tuple
    effector_names: tuple
    quality: dict = field(default_factory=dict)

    @property
    def nnz(self) -> int:
        return len(self.indices)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Model:
    """A mesh turned into arrays for the energy (device arrays are pytree leaves; the
    sparsity pattern and mesh live in `static`)."""

    nodes: jax.Array          # (n_nodes, 3) reference positions [m]
    cells: jax.Array          # (n_el, n_en)
    dNdX: jax.Array           # (n_el, n_q, n_en, 3) [1/m]
    qweights: jax.Array       # (n_el, n_q) [m^3]
    free: jax.Array           # (n_free,) indices into the flat (3 n_nodes) dof vector
    pad_weights: jax.Array    # (n_pads, n_nodes) share of each pad's force per node [-]
    pad_dirs: jax.Array       # (n_pads, 3) unit directions
    nodal_volume: jax.Array   # (n_nodes,) int N_a dV [m^3] (consistent body-force weights)
    chamber: jax.Array        # (n_faces, 6) TRI6 faces, normals out of the cavity
    chamber_v0: jax.Array     # () reference chamber volume [m^3]
    bars: jax.Array           # (n_bars, 2) constraint-layer segments
    bar_l0: jax.Array         # (n_bars,) rest lengths [m]
    bar_EA: jax.Array         # (n_bars,) axial stiffness of each segment's chain [N] (its share of the layer's)
    u_fixed: jax.Array        # (n_nodes, 3) prescribed displacement of the held nodes [m] (zero: clamped)
    tet_map: jax.Array        # (n_el, (3 n_en)^2) position in CSC data (nnz = dropped)
    face_map: jax.Array       # (n_faces, 18^2)
    bar_map: jax.Array        # (n_bars, 6^2)
    effectors: dict           # name -> (element (k,), N (k, n_en), dNdX (k, n_en, 3))
    static: ModelStatic = field(metadata=dict(static=True))


# ---------------------------------------------------------------- building


def _pad_weights(mesh: Mesh, faces: np.ndarray, pad: Pad, subdiv: int = 12) -> np.ndarray:
    """Nodal shares of a unit pad force: w_a = int phi N_a dA / int phi dA, phi a smooth bump
    (1 - (d/r)^2)^2 of radius r around the centre, integrated on subdivided faces so the load
    is independent of how the mesh cuts the pad."""
    centre, normal = np.asarray(pad.centre, float), np.asarray(pad.normal, float)
    normal = normal / np.linalg.norm(normal)
    cen, nrm, area = face_centroids_normals(mesh.nodes, faces)
    size = np.sqrt(2 * area)
    near = (nrm @ normal > 0.99) & (np.linalg.norm(cen - centre, axis=1) < pad.radius + 2 * size)
    if not near.any():
        raise MeshError(f"mesh {mesh.name!r}: pad {pad.name!r} at {np.round(centre * 1e3, 3).tolist()} mm "
                        f"touches no boundary face with normal {normal.tolist()}")
    # sample points: centroids of a uniform subdivision of the reference triangle
    i, j = np.meshgrid(np.arange(subdiv), np.arange(subdiv), indexing="ij")
    up = (i + j) < subdiv
    pts = [np.stack([(i[up] + 1 / 3), (j[up] + 1 / 3)], -1) / subdiv]
    down = (i + j) < subdiv - 1
    pts.append(np.stack([(i[down] + 2 / 3), (j[down] + 2 / 3)], -1) / subdiv)
    uv = np.concatenate(pts)
    L = np.stack([1 - uv.sum(1), uv[:, 0], uv[:, 1]], axis=1)
    N, _ = tri_shape(L, faces.shape[1])
    w = np.zeros(mesh.n_nodes)
    for f in np.flatnonzero(near):
        x = N @ mesh.nodes[faces[f]]
        d = np.linalg.norm(x - centre, axis=1) / pad.radius
        phi = np.where(d < 1, (1 - d ** 2) ** 2, 0.0) * area[f] / len(uv)
        np.add.at(w, faces[f], N.T @ phi)
    if w.sum() <= 0:
        raise MeshError(f"mesh {mesh.name!r}: pad {pad.name!r} has zero area on the surface")
    return w / w.sum()


def _face_load_weights(mesh: Mesh, faces: np.ndarray, load: FaceLoad, tol: float = 1e-9) -> np.ndarray:
    """Nodal shares (n_nodes,) of a unit uniform traction resultant on the faces of the plane."""
    on = np.all(np.abs(mesh.nodes[faces[:, :3], load.axis] - load.at) < tol, axis=1)
    if not on.any():
        raise MeshError(f"mesh {mesh.name!r}: face load {load.name!r}: no boundary face on the plane "
                        f"{'xyz'[load.axis]} = {load.at:g} m")
    _, _, area = face_centroids_normals(mesh.nodes, faces[on])
    N, _ = tri_shape(TRI_QUAD_POINTS, faces.shape[1])  # (n_q, n_fn): degree 4, exact for N_a
    w = np.zeros(mesh.n_nodes)
    np.add.at(w, faces[on], area[:, None] * (TRI_QUAD_WEIGHTS @ N)[None, :])
    return w / area.sum()


def load_weights(mesh: Mesh, faces: np.ndarray, load) -> np.ndarray:
    """Nodal shares (n_nodes,) of a unit force of a Pad or a FaceLoad."""
    return _face_load_weights(mesh, faces, load) if isinstance(load, FaceLoad) else _pad_weights(mesh, faces, load)


def load_direction(load) -> np.ndarray:
    """The unit world direction (3,) of a Pad's (default: -normal) or a FaceLoad's force."""
    if isinstance(load, Pad) and load.direction is None:
        d = -np.asarray(load.normal, float)
    else:
        d = np.asarray(load.direction, float)
    return d / np.linalg.norm(d)


def dof_indices(conn: np.ndarray) -> np.ndarray:
    """Flat dof indices (k, 3 n) (node-major, x y z) of the nodes of connectivity conn (k, n)."""
    return (3 * conn[:, :, None] + np.arange(3)).reshape(len(conn), -1)


def _block_map(conn: np.ndarray, dof_to_free: np.ndarray, keys: np.ndarray, n_free: int) -> np.ndarray:
    """CSC data positions of every (row, col) pair of each block's dofs (nnz where dropped)."""
    fr = dof_to_free[dof_indices(conn)]
    rows = np.repeat(fr[:, :, None], fr.shape[1], axis=2)
    cols = np.repeat(fr[:, None, :], fr.shape[1], axis=1)
    ok = (rows >= 0) & (cols >= 0)
    k = np.where(ok, cols * n_free + rows, -1).reshape(len(conn), -1)
    pos = np.searchsorted(keys, k)
    return np.where(ok.reshape(len(conn), -1), pos, len(keys)).astype(np.int32)


def _block_pairs(conn, dof_to_free, n_free):
    fr = dof_to_free[dof_indices(conn)]
    r = np.repeat(fr[:, :, None], fr.shape[1], axis=2).ravel()
    c = np.repeat(fr[:, None, :], fr.shape[1], axis=1).ravel()
    ok = (r >= 0) & (c >= 0)
    return np.unique(c[ok].astype(np.int64) * n_free + r[ok])


def layer_bars(nodes: np.ndarray, layer, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """The constraint layer's segments: (bars (n_bars, 2) node pairs, share (n_bars,) [-]).

    layer: node indices, either of one straight line or of a flat strip (the nodes of a face
    within the layer's width). The nodes are grouped into lines along the layer's axis (its
    longest extent) and each line becomes a chain of segments between neighbouring nodes. A
    line's share of the layer's EA is its tributary width across the strip (trapezoid rule
    over the lines' transverse positions, summing to 1): a bonded strip acts as a membrane,
    which converges under mesh refinement, where a single constrained node line (a line load
    on a continuum, logarithmically singular) would constrain less on every finer mesh."""
    layer = np.asarray(layer, int)
    if layer.size < 2:
        return np.zeros((0, 2), int), np.zeros(0)
    X = nodes[layer]
    axis = int(np.argmax(np.ptp(X, axis=0)))
    across = [b for b in range(3) if b != axis]

    def clusters(v):  # coordinates within tol of their neighbour are one position
        order = np.argsort(v, kind="stable")
        ids = np.empty(len(v), int)
        ids[order] = np.cumsum(np.r_[0, np.diff(v[order]) > tol])
        return ids

    _, which = np.unique(np.stack([clusters(X[:, b]) for b in across], 1), axis=0, return_inverse=True)
    which = which.reshape(-1)
    n_lines = int(which.max()) + 1
    if n_lines == 1:
        share_of_line = np.ones(1)
    else:
        spread = np.ptp(X[:, across], axis=0)
        if np.min(spread) > tol:
            raise ValueError("constraint layer: its nodes neither lie on one straight line nor on a flat strip "
                             f"(they spread over {spread.round(6).tolist()} m across its axis)")
        s = np.bincount(which, X[:, across[int(np.argmax(spread))]]) / np.bincount(which)  # each line's position
        order = np.argsort(s)
        edges = np.r_[s[order][0], 0.5 * (s[order][1:] + s[order][:-1]), s[order][-1]]  # halfway between lines
        share_of_line = np.zeros(len(s))
        share_of_line[order] = np.diff(edges) / (edges[-1] - edges[0])
    bars, share = [], []
    for j in range(n_lines):
        idx = layer[which == j]
        idx = idx[np.argsort(nodes[idx, axis], kind="stable")]
        bars.append(np.stack([idx[:-1], idx[1:]], axis=1))
        share.append(np.full(len(idx) - 1, share_of_line[j]))
    return np.concatenate(bars).astype(int), np.concatenate(share)


def build_model(mesh: Mesh, material="neo_hookean", pads: tuple = (),
                constraint_EA: float = 0.0, prescribed: dict | None = None) -> Model:
    """Assemble the static model arrays of a checked mesh.

    mesh: with node set "clamped" (all components held) and/or symmetry sets fixed_x,
    fixed_y, fixed_z (one component held); optional face set "chamber", node set
    "constraint_layer" (one straight node line, or the nodes of a flat strip: see `layer_bars`;
    needs constraint_EA [N] > 0, the whole layer's axial stiffness) and point sets
    (embedded effectors). pads: Pad or FaceLoad specs, in the order of Params.forces.
    prescribed: node-set name -> displacement (3,) [m] those nodes are held at (all components;
    a non-zero clamp: a displacement-driven test). Newton and load stepping ramp the loads in
    Params, not these: they are imposed from the first iteration.
    """
    check_material(material)
    if not any(k in mesh.node_sets for k in ("clamped",) + SYMMETRY_SETS):
        raise MeshError(f"mesh {mesh.name!r}: node set 'clamped' (or symmetry sets {SYMMETRY_SETS}) is required "
                        "(no rigid-body motion allowed)")
    quality = check_mesh(mesh)
    etype = mesh.etype
    n_nodes = mesh.n_nodes
    dNdX, qw = element_geometry(mesh.nodes, mesh.cells, etype)

    fixed = np.zeros(3 * n_nodes, bool)
    fixed[(3 * np.asarray(mesh.node_sets.get("clamped", []), int)[:, None] + np.arange(3)).ravel()] = True
    u_fixed = np.zeros((n_nodes, 3))
    for name, d in (prescribed or {}).items():
        if name not in mesh.node_sets:
            raise MeshError(f"mesh {mesh.name!r}: prescribed displacement on {name!r}, which is not a node set "
                            f"{sorted(mesh.node_sets)}")
        d = np.asarray(d, float)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ValueError(f"prescribed displacement of {name!r} must be 3 finite numbers [m], got {d.tolist()}")
        idx = np.asarray(mesh.node_sets[name], int)
        fixed[(3 * idx[:, None] + np.arange(3)).ravel()] = True
        u_fixed[idx] = d
    for axis, name in enumerate(SYMMETRY_SETS):  # symmetry planes: one component held
        fixed[3 * np.asarray(mesh.node_sets.get(name, []), int) + axis] = True
    free = np.flatnonzero(~fixed)
    dof_to_free = -np.ones(3 * n_nodes, np.int64)
    dof_to_free[free] = np.arange(len(free))
    n_free = len(free)

    chamber = np.asarray(mesh.face_sets.get("chamber", np.zeros((0, 6), int)), int)
    if chamber.size and chamber.shape[1] != 6:
        raise MeshError("chamber faces must be TRI6 (use a TET10 mesh for pressure loads)")
    bars, share = layer_bars(mesh.nodes, mesh.node_sets.get("constraint_layer", np.zeros(0, int)))
    clamped = np.zeros(n_nodes, bool)
    clamped[mesh.node_sets.get("clamped", [])] = True
    moving = ~(clamped[bars[:, 0]] & clamped[bars[:, 1]])  # segments fixed at both ends do nothing
    bars, share = bars[moving], share[moving]
    if len(bars) and constraint_EA <= 0:
        raise ValueError("a constraint layer needs constraint_EA > 0 [N]")
    bar_l0 = np.linalg.norm(mesh.nodes[bars[:, 1]] - mesh.nodes[bars[:, 0]], axis=1) if len(bars) else np.zeros(0)

    keys = np.unique(np.concatenate([
        _block_pairs(mesh.cells, dof_to_free, n_free),
        _block_pairs(chamber, dof_to_free, n_free) if len(chamber) else np.zeros(0, np.int64),
        _block_pairs(bars, dof_to_free, n_free) if len(bars) else np.zeros(0, np.int64),
    ]))
    cols, rows = keys // n_free, keys % n_free
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n_free))]).astype(np.int32)

    faces = boundary_faces(mesh)
    pad_w = np.stack([load_weights(mesh, faces, p) for p in pads]) if pads else np.zeros((0, n_nodes))
    pad_d = np.array([load_direction(p) for p in pads]).reshape(-1, 3)

    Nq, _ = tet_shape(etype.quad_points, etype.n_nodes)  # (n_q, n_en)
    nodal_volume = np.zeros(n_nodes)
    np.add.at(nodal_volume, mesh.cells, qw @ Nq)

    effectors = {}
    for name, pts in mesh.point_sets.items():
        emb = embed_points(mesh, pts, set_name=name)
        effectors[name] = (jnp.asarray(emb.element), jnp.asarray(emb.N), jnp.asarray(emb.dNdX))

    static = ModelStatic(mesh, material, n_free, indptr, rows.astype(np.int32),
                         tuple(p.name for p in pads), tuple(effectors), quality)
    empty_map = np.zeros((0, 1), np.int32)
    model = Model(
        nodes=jnp.asarray(mesh.nodes), cells=jnp.asarray(mesh.cells), dNdX=jnp.asarray(dNdX),
        qweights=jnp.asarray(qw), free=jnp.asarray(free), pad_weights=jnp.asarray(pad_w),
        pad_dirs=jnp.asarray(pad_d), nodal_volume=jnp.asarray(nodal_volume),
        chamber=jnp.asarray(chamber), chamber_v0=jnp.asarray(0.0), bars=jnp.asarray(bars),
        bar_l0=jnp.asarray(bar_l0), bar_EA=jnp.asarray(float(constraint_EA) * share), u_fixed=jnp.asarray(u_fixed),
        tet_map=jnp.asarray(_block_map(mesh.cells, dof_to_free, keys, n_free)),
        face_map=jnp.asarray(_block_map(chamber, dof_to_free, keys, n_free) if len(chamber) else empty_map),
        bar_map=jnp.asarray(_block_map(bars, dof_to_free, keys, n_free) if len(bars) else empty_map),
        effectors=effectors, static=static,
    )
    v0 = chamber_volume(model, jnp.zeros((n_nodes, 3))) if len(chamber) else 0.0
    return replace(model, chamber_v0=jnp.asarray(v0))


# ---------------------------------------------------------------- energy


def full_displacement(model: Model, u: jax.Array) -> jax.Array:
    """(n_nodes, 3) displacement field U [m] from the free dof vector u (n_free,): the held
    dofs at their prescribed values (zero where clamped). The public convention: lower-case u
    is the free vector (energy, residual, tangent, equilibrium results), upper-case U the full
    field (internal and external forces, effectors, strain energy); this is the one conversion."""
    n = model.nodes.shape[0]
    return model.u_fixed.reshape(-1).astype(u.dtype).at[model.free].set(u).reshape(n, 3)


def deformation_gradients(u_e, dNdX):
    """F (n_q, 3, 3) at the quadrature points of one element from its nodal u_e (n_en, 3)."""
    return jnp.eye(3) + jnp.einsum("ai,qaj->qij", u_e, dNdX)


def _tet_energy(material, u_e, dNdX, w, E, nu):
    F = deformation_gradients(u_e, dNdX)
    psi = jax.vmap(energy_density, in_axes=(None, 0, None, None))(material, F, E, nu)
    return jnp.dot(w, psi)


def element_stiffness(material, ue, dNdX, w, E, nu):
    """Element stiffness matrices (n_el, 3 n_en, 3 n_en) [N/m] of the body energy at element
    displacements ue (n_el, n_en, 3), dNdX (n_el, n_q, n_en, 3) [1/m], weights w (n_el, n_q) [m^3]:
    K_(ai)(bk) = sum_q w_q G_aj C_ijkl(F_q) G_bl with G_a = dN_a/dX and C = dP/dF.

    Neo-Hookean in closed form: C_ijkl = mu d_ik d_jl + (mu - lam ln J) H_il H_kj + lam H_ij H_kl
    (H = F^-T) contracts to mu (G_a . G_b) d_ik + (mu - lam ln J) h_bi h_ak + lam h_ai h_bk with
    h_a = H G_a: three rank-n_q products per element instead of the 9 x 9 tangent contracted
    with every node pair (2.5x faster assembly). Other laws contract `material_tangent`."""
    n_el, n_q, n_en, _ = dNdX.shape
    F = jax.vmap(deformation_gradients)(ue, dNdX).reshape(-1, 3, 3)
    if material == "neo_hookean":
        H, a, mu, lam = neo_hookean_tangent_terms(F, E, nu)
        h = jnp.einsum("eqij,eqaj->eqai", H.reshape(n_el, n_q, 3, 3), dNdX).reshape(n_el, n_q, 3 * n_en)
        K_lam = jnp.einsum("eq,eqx,eqy->exy", w * lam, h, h).reshape(n_el, n_en, 3, n_en, 3)
        # (mu - lam ln J) h_bi h_ak: the same product with the node indices swapped
        K_geo = jnp.einsum("eq,eqx,eqy->exy", w * a.reshape(n_el, n_q), h, h).reshape(n_el, n_en, 3, n_en, 3)
        gram = jnp.einsum("eq,eqaj,eqbj->eab", w * mu, dNdX, dNdX)
        K = K_lam + K_geo.transpose(0, 3, 2, 1, 4) + gram[:, :, None, :, None] * jnp.eye(3)[None, None, :, None, :]
    else:
        C = material_tangent(material, F, E, nu).reshape(n_el, n_q, 3, 3, 3, 3)
        K = jnp.einsum("eq,eqijkl,eqaj,eqbl->eaibk", w, C, dNdX, dNdX)
    return K.reshape(n_el, 3 * n_en, 3 * n_en)


_Q_N, _Q_DN = tri_shape(np.concatenate([1 - TRI_QUAD_POINTS[:, 1:].sum(1, keepdims=True),
                                        TRI_QUAD_POINTS[:, 1:]], axis=1), 6)


def _face_volume(x_f):
    """(1/3) int x . n dA over one TRI6 face with nodal positions x_f (6, 3), exact (degree 4)."""
    x = _Q_N @ x_f
    xu = jnp.einsum("qa,ai->qi", _Q_DN[:, :, 0], x_f)
    xv = jnp.einsum("qa,ai->qi", _Q_DN[:, :, 1], x_f)
    return jnp.sum(TRI_QUAD_WEIGHTS * 0.5 * jnp.einsum("qi,qi->q", x, jnp.cross(xu, xv))) / 3.0


def chamber_volume(model: Model, u_full: jax.Array) -> jax.Array:
    """Enclosed chamber volume [m^3] at nodal displacement u_full (n_nodes, 3)."""
    x = model.nodes + u_full
    return jnp.sum(jax.vmap(_face_volume)(x[model.chamber]))


def bar_energy(x_b, l0, EA):
    """Penalty energy [J] of one constraint-layer segment: ends x_b (2, 3) [m], rest length l0 [m],
    axial stiffness EA [N] (CableConstraint-like, a stiff bar: EA / (2 l0) (l - l0)^2)."""
    l = jnp.linalg.norm(x_b[1] - x_b[0])
    return 0.5 * EA / l0 * (l - l0) ** 2


def external_forces(model: Model, params: Params) -> jax.Array:
    """Dead nodal loads (n_nodes, 3) [N]: pad forces along their directions plus gravity."""
    pads = jnp.einsum("k,kn,ki->ni", params.forces, model.pad_weights, model.pad_dirs)
    return pads + params.density * model.nodal_volume[:, None] * params.gravity[None, :]


def _tet_forces(material, u_e, dNdX, w, E, nu):
    """Element internal forces (n_en, 3) [N]: sum_q w_q P(F_q) grad N_a."""
    F = deformation_gradients(u_e, dNdX)
    P = jax.vmap(first_piola, in_axes=(None, 0, None, None))(material, F, E, nu)
    return jnp.einsum("q,qij,qaj->ai", w, P, dNdX)


def _energy_without_body(model: Model, u: jax.Array, params: Params) -> jax.Array:
    U = full_displacement(model, u)
    e = -jnp.sum(external_forces(model, params) * U)
    if model.chamber.shape[0]:
        e = e - params.scale * params.pressure * (chamber_volume(model, U) - model.chamber_v0)
    if model.bars.shape[0]:
        x = model.nodes + U
        e = e + jnp.sum(jax.vmap(bar_energy)(x[model.bars], model.bar_l0, model.bar_EA))
    return e


def strain_energy(model: Model, U: jax.Array, params: Params) -> jax.Array:
    """The body's elastic strain energy [J] at the displacement field U (n_nodes, 3) [m], scale
    factor included (the chamber's and the layer's terms are in `energy`)."""
    e = sum(c * jnp.sum(jax.vmap(_tet_energy, in_axes=(None, 0, 0, 0, None, None))(
        law, U[model.cells], model.dNdX, model.qweights, params.E, params.nu))
        for law, c in body_laws(model.static.material, params))
    return params.scale * e


def energy(model: Model, u: jax.Array, params: Params) -> jax.Array:
    """Total potential energy Pi(u) [J] of the free dof vector u (n_free,) [m]."""
    return strain_energy(model, full_displacement(model, u), params) + _energy_without_body(model, u, params)


def internal_forces(model: Model, U: jax.Array, params: Params) -> jax.Array:
    """Elastic nodal forces (n_nodes, 3) [N] of the body at nodal displacement U (n_nodes, 3),
    scale factor included; at the clamped nodes they are the negated support reactions."""
    fe = sum(c * jax.vmap(_tet_forces, in_axes=(None, 0, 0, 0, None, None))(
        law, U[model.cells], model.dNdX, model.qweights, params.E, params.nu)
        for law, c in body_laws(model.static.material, params))
    return jnp.zeros_like(U).at[model.cells].add(params.scale * fe)


def residual(model: Model, u: jax.Array, params: Params) -> jax.Array:
    """r = dPi/du (n_free,) [N]: internal minus external forces at the free dofs."""
    f_body = internal_forces(model, full_displacement(model, u), params).reshape(-1)[model.free]
    return f_body + jax.grad(_energy_without_body, argnums=1)(model, u, params)


def tangent_values(model: Model, u: jax.Array, params: Params) -> jax.Array:
    """Tangent stiffness K = d^2 Pi / du^2 as CSC data (nnz,) on model.static's pattern [N/m].

    Element stiffnesses (`element_stiffness`, batched over elements) are summed into the fixed
    pattern with one scatter-add (no Python loop over elements); the chamber's and the layer's
    small blocks come from autodiff Hessians."""
    U = full_displacement(model, u)
    nnz = model.static.nnz
    mat = model.static.material

    # the scale factor goes into the quadrature weights: one pass over the element matrices less
    He = sum(element_stiffness(law, U[model.cells], model.dNdX, c * params.scale * model.qweights, params.E, params.nu)
             for law, c in body_laws(mat, params))
    data = jnp.zeros(nnz + 1, u.dtype).at[model.tet_map.ravel()].add(He.ravel())
    if model.chamber.shape[0]:
        x = model.nodes + U
        Hf = jax.vmap(jax.hessian(lambda xf: _face_volume(xf.reshape(6, 3))))(
            x[model.chamber].reshape(model.chamber.shape[0], -1))
        data = data.at[model.face_map.ravel()].add((-params.scale * params.pressure * Hf).ravel())
    if model.bars.shape[0]:
        x = model.nodes + U
        Hb = jax.vmap(jax.hessian(lambda xb, l0, ea: bar_energy(xb.reshape(2, 3), l0, ea)))(
            x[model.bars].reshape(model.bars.shape[0], -1), model.bar_l0, model.bar_EA)
        data = data.at[model.bar_map.ravel()].add(Hb.ravel())
    return data[:nnz]


# ---------------------------------------------------------------- effectors


def effector_element_displacements(model: Model, u_full: jax.Array, name: str) -> jax.Array:
    """(k, n_en, 3) [m]: the displacement of the element holding each point of set `name`."""
    return u_full[model.cells[model.effectors[name][0]]]


def embedded_positions(model: Model, name: str, ue: jax.Array) -> jax.Array:
    """Positions (k, 3) [m] of the points of set `name` from their elements' displacements ue
    (k, n_en, 3) (see `effector_element_displacements`)."""
    elem, N, _ = model.effectors[name]
    return jnp.einsum("ka,kai->ki", N, model.nodes[model.cells[elem]] + ue)


def embedded_tangents(model: Model, name: str, ue: jax.Array, direction=(1.0, 0.0, 0.0)) -> jax.Array:
    """Deformed images F d (k, 3) of a reference material direction d at the points of set
    `name`, from their elements' displacements ue (k, n_en, 3)."""
    _, _, dNdX = model.effectors[name]
    d = jnp.asarray(direction, float)
    return d[None, :] + jnp.einsum("kai,kaj,j->ki", ue, dNdX, d)


def embedded_angles(model: Model, name: str, ue: jax.Array, plane=(0, 2)) -> jax.Array:
    """Orientation (k,) [rad] of the sensor-line tangent in a bending plane, atan2(t_b, t_a),
    from the elements' displacements ue (k, n_en, 3).

    Zero at rest for a line along the plane's first axis; atan2 of the tangent has a finite
    gradient at the rest state (a polar decomposition or SVD of F would not)."""
    t = embedded_tangents(model, name, ue)
    return jnp.arctan2(t[:, plane[1]], t[:, plane[0]])


def effector_positions(model: Model, u_full: jax.Array, name: str) -> jax.Array:
    """Current positions (k, 3) [m] of the embedded point set `name` (SOFA PositionEffector)."""
    return embedded_positions(model, name, effector_element_displacements(model, u_full, name))


def effector_tangents(model: Model, u_full: jax.Array, name: str, direction=(1.0, 0.0, 0.0)) -> jax.Array:
    """Deformed images F d (k, 3) of a reference material direction d at the embedded points."""
    return embedded_tangents(model, name, effector_element_displacements(model, u_full, name), direction)


def effector_angles(model: Model, u_full: jax.Array, name: str, plane=(0, 2)) -> jax.Array:
    """`embedded_angles` of the nodal displacement u_full (n_nodes, 3)."""
    return embedded_angles(model, name, effector_element_displacements(model, u_full, name), plane)


def constraint_length_error(model: Model, u_full: jax.Array) -> jax.Array:
    """Largest relative length change (l - l0)/l0 of the constraint-layer segments [-]."""
    x = model.nodes + u_full
    l = jnp.linalg.norm(x[model.bars[:, 1]] - x[model.bars[:, 0]], axis=1)
    return jnp.max(jnp.abs(l - model.bar_l0) / model.bar_l0)


def total_length_error(model: Model, u_full: jax.Array) -> jax.Array:
    """Relative change of the constraint layer's total length [-] (signed)."""
    x = model.nodes + u_full
    l = jnp.linalg.norm(x[model.bars[:, 1]] - x[model.bars[:, 0]], axis=1)
    return jnp.sum(l) / jnp.sum(model.bar_l0) - 1.0
