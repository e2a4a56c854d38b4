"""Tetrahedral elements (TET4, TET10) and quadratic/linear triangle faces.

Node ordering follows VTK (so a solved state opens in ParaView without reordering):
TET10 = 4 corners, then the mid-edge nodes of edges (0,1), (1,2), (0,2), (0,3), (1,3), (2,3).
TRI6 = 3 corners, then the mid-edge nodes of (0,1), (1,2), (0,2).

Shape functions are written in barycentric coordinates L (L0 = 1 - xi - eta - zeta), so
the same functions serve embedding (SOFA's barycentric mapping, quadratic for TET10).
All element geometry here is straight-sided: mid-edge nodes sit at edge midpoints, the
Jacobian is constant per element and barycentric coordinates are exact natural coordinates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TET10_EDGES = np.array([(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)])
TRI6_EDGES = np.array([(0, 1), (1, 2), (0, 2)])


@dataclass(frozen=True)
class ElementType:
    """A tetrahedral element: nodes per element and its volume quadrature rule.

    `quad_points` are barycentric (n_q, 4); `quad_weights` (n_q,) sum to 1 (fraction of the
    element volume). TET10 uses the 4-point degree-2 rule (exact for its linear-elastic
    stiffness on straight-sided elements); TET4 the 1-point centroid rule.
    """

    name: str
    n_nodes: int
    vtk_cell_type: int
    quad_points: np.ndarray
    quad_weights: np.ndarray


_a, _b = 0.5854101966249685, 0.1381966011250105
TET4 = ElementType("TET4", 4, 10, np.full((1, 4), 0.25), np.ones(1))
TET10 = ElementType(
    "TET10", 10, 24,
    np.array([[_a, _b, _b, _b], [_b, _a, _b, _b], [_b, _b, _a, _b], [_b, _b, _b, _a]]),
    np.full(4, 0.25),
)
ELEMENTS = {"TET4": TET4, "TET10": TET10}


def tet_shape(L: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Shape functions and their derivatives with respect to barycentric coordinates.

    L: (..., 4) barycentric coordinates. Returns N (..., n_nodes) and dN/dL (..., n_nodes, 4).
    Works with numpy and jax.numpy inputs alike (only arithmetic and stacking).
    """
    L = np.asarray(L, dtype=float)
    if n_nodes == 4:
        N = L
        dN = np.broadcast_to(np.eye(4), L.shape[:-1] + (4, 4)).copy()
        return N, dN
    corners = L * (2.0 * L - 1.0)
    mids = np.stack([4.0 * L[..., i] * L[..., j] for i, j in TET10_EDGES], axis=-1)
    N = np.concatenate([corners, mids], axis=-1)
    dN = np.zeros(L.shape[:-1] + (10, 4))
    for i in range(4):
        dN[..., i, i] = 4.0 * L[..., i] - 1.0
    for k, (i, j) in enumerate(TET10_EDGES):
        dN[..., 4 + k, i] = 4.0 * L[..., j]
        dN[..., 4 + k, j] = 4.0 * L[..., i]
    return N, dN


def barycentric_gradients(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients dL/dX of barycentric coordinates and signed volumes.

    corners: (n_el, 4, 3) corner positions [m]. Returns dL/dX (n_el, 4, 3) [1/m] and the
    signed volume (n_el,) [m^3] (positive for a right-handed corner ordering).
    """
    D = corners[:, 1:, :] - corners[:, :1, :]  # rows: edges 0->1, 0->2, 0->3
    vol = np.linalg.det(D) / 6.0
    Dinv = np.linalg.inv(D)  # columns give d(L1,L2,L3)/dX
    dL = np.zeros(corners.shape[:1] + (4, 3))
    dL[:, 1:, :] = np.transpose(Dinv, (0, 2, 1))
    dL[:, 0, :] = -dL[:, 1:, :].sum(axis=1)
    return dL, vol


def element_geometry(nodes: np.ndarray, cells: np.ndarray, etype: ElementType):
    """Per-quadrature-point shape-function gradients and integration weights.

    nodes (n_nodes, 3) [m], cells (n_el, n_en). Returns dN/dX (n_el, n_q, n_en, 3) [1/m]
    and weights (n_el, n_q) [m^3] (quadrature weight times element volume).
    """
    dL, vol = barycentric_gradients(nodes[cells[:, :4]])
    _, dN_dL = tet_shape(etype.quad_points, etype.n_nodes)  # (n_q, n_en, 4)
    dNdX = np.einsum("qaj,ejk->eqak", dN_dL, dL)
    return dNdX, vol[:, None] * etype.quad_weights[None, :]


# Dunavant's 6-point degree-4 triangle rule (barycentric points, weights sum to 1): degree 4
# integrates x . (dx/du x dx/dv) on a quadratic face exactly, so the chamber volume and its
# derivative (the pressure load) are exact for TRI6 faces.
_t1, _t2 = 0.445948490915965, 0.091576213509771
_w1, _w2 = 0.223381589678011, 0.109951743655322
TRI_QUAD_POINTS = np.array([
    [1 - 2 * _t1, _t1, _t1], [_t1, 1 - 2 * _t1, _t1], [_t1, _t1, 1 - 2 * _t1],
    [1 - 2 * _t2, _t2, _t2], [_t2, 1 - 2 * _t2, _t2], [_t2, _t2, 1 - 2 * _t2],
])
TRI_QUAD_WEIGHTS = np.array([_w1, _w1, _w1, _w2, _w2, _w2])


def tri_shape(L: np.ndarray, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle shape functions N (..., n_nodes) and dN/d(u, v) (..., n_nodes, 2).

    L: (..., 3) barycentric coordinates with u = L1, v = L2.
    """
    L = np.asarray(L, dtype=float)
    if n_nodes == 3:
        dN = np.broadcast_to(np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]), L.shape[:-1] + (3, 2))
        return L, dN.copy()
    corners = L * (2.0 * L - 1.0)
    mids = np.stack([4.0 * L[..., i] * L[..., j] for i, j in TRI6_EDGES], axis=-1)
    N = np.concatenate([corners, mids], axis=-1)
    dN_dL = np.zeros(L.shape[:-1] + (6, 3))
    for i in range(3):
        dN_dL[..., i, i] = 4.0 * L[..., i] - 1.0
    for k, (i, j) in enumerate(TRI6_EDGES):
        dN_dL[..., 3 + k, i] = 4.0 * L[..., j]
        dN_dL[..., 3 + k, j] = 4.0 * L[..., i]
    # chain rule: L0 = 1 - u - v, L1 = u, L2 = v
    dN = np.stack([dN_dL[..., 1] - dN_dL[..., 0], dN_dL[..., 2] - dN_dL[..., 0]], axis=-1)
    return N, dN
