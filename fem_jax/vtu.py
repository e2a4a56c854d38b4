"""Export of a solved state to VTK's XML unstructured grid (.vtu, opens in ParaView)."""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .files import atomic_write
from .materials import cauchy_stress
from .model import Model, Params, deformation_gradients


def element_stress(model: Model, U: jax.Array, params: Params) -> np.ndarray:
    """Cauchy stress (n_el, 3, 3) [Pa] averaged over each element's quadrature points."""
    mat = model.static.material
    F = jax.vmap(deformation_gradients)(U[model.cells], model.dNdX)  # (n_el, n_q, 3, 3)
    sig = jax.vmap(jax.vmap(lambda f: cauchy_stress(mat, f, params.E * params.scale, params.nu)))(F)
    w = model.qweights / model.qweights.sum(axis=1, keepdims=True)
    return np.asarray(jnp.einsum("eq,eqij->eij", w, sig))


def von_mises(sig: np.ndarray) -> np.ndarray:
    """Von Mises equivalent stress (...,) [Pa] of stress tensors (..., 3, 3)."""
    dev = sig - np.trace(sig, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) / 3
    return np.sqrt(1.5 * np.sum(dev * dev, axis=(-2, -1)))


def _array(name, data, ncomp):
    flat = " ".join(f"{v:.10g}" for v in np.asarray(data, float).ravel())
    return f'<DataArray type="Float64" Name="{name}" NumberOfComponents="{ncomp}" format="ascii">{flat}</DataArray>'


def write_vtu(path: str | Path, model: Model, U: jax.Array, params: Params) -> Path:
    """Write reference nodes, TET4/TET10 cells, point field `displacement` [m] and cell
    fields `cauchy_stress` [Pa] and `von_mises` [Pa]. Written atomically (temp file + rename)
    so an interrupted export never leaves a truncated file in place of a good one."""
    path = Path(path)
    mesh = model.static.mesh
    sig = element_stress(model, U, params)
    n_en = mesh.cells.shape[1]
    offsets = n_en * np.arange(1, len(mesh.cells) + 1)
    types = np.full(len(mesh.cells), mesh.etype.vtk_cell_type)
    xml = f"""<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian">
<UnstructuredGrid><Piece NumberOfPoints="{mesh.n_nodes}" NumberOfCells="{len(mesh.cells)}">
<Points>{_array("Points", mesh.nodes, 3)}</Points>
<Cells>
<DataArray type="Int64" Name="connectivity" format="ascii">{" ".join(map(str, mesh.cells.ravel()))}</DataArray>
<DataArray type="Int64" Name="offsets" format="ascii">{" ".join(map(str, offsets))}</DataArray>
<DataArray type="UInt8" Name="types" format="ascii">{" ".join(map(str, types))}</DataArray>
</Cells>
<PointData Vectors="displacement">{_array("displacement", U, 3)}</PointData>
<CellData Scalars="von_mises">{_array("cauchy_stress", sig.reshape(-1, 9), 9)}{_array("von_mises", von_mises(sig), 1)}</CellData>
</Piece></UnstructuredGrid>
</VTKFile>
"""
    return atomic_write(path, xml)
