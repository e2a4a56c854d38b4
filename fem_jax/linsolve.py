"""Linear solves with the tangent operator, swappable by name.

Measured here (DESIGN.md and experiments/bench_linsolve.py): a sparse direct factorisation on
the host beats dense and Jacobi-CG solves in JAX by 50-5,000x at these sizes, so the default
is SciPy's SuperLU called through `jax.pure_callback` (about 60 us per round trip). SuperLU
is a general LU with partial pivoting: it handles what constraints and follower loads can make
of the matrix (indefinite, unsymmetric). "dense" is a JAX-native LU, kept as a reference for
tests and for accelerators.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .model import ModelStatic

LINEAR_SOLVERS = ("superlu", "dense")


def csc_matrix(static: ModelStatic, data: np.ndarray) -> sp.csc_matrix:
    """SciPy CSC matrix (n_free, n_free) from tangent data on the model's pattern."""
    n = static.n_free
    return sp.csc_matrix((np.asarray(data), static.indices, static.indptr), shape=(n, n))


def superlu_factor(static: ModelStatic, data: np.ndarray):
    """SuperLU factorisation; the minimum-degree ordering on A^T + A suits the symmetric
    pattern of FEM tangents (fewer fill-ins than the COLAMD default)."""
    return spla.splu(csc_matrix(static, data), permc_spec="MMD_AT_PLUS_A",
                     diag_pivot_thresh=0.1, options=dict(SymmetricMode=True))


def _host_superlu(static: ModelStatic, transpose: bool):
    def solve(data, rhs):
        data, rhs = np.asarray(data), np.asarray(rhs)
        try:
            x = superlu_factor(static, data).solve(rhs, trans="T" if transpose else "N")
        except RuntimeError:  # exactly singular: report NaN, Newton treats it as a failed step
            x = np.full_like(rhs, np.nan)
        return x.astype(rhs.dtype)
    return solve


def _dense(static: ModelStatic, data, transpose: bool):
    n = static.n_free
    cols = np.repeat(np.arange(n), np.diff(static.indptr))
    A = jnp.zeros((n, n), data.dtype).at[static.indices, cols].set(data)
    return A.T if transpose else A


def solve(static: ModelStatic, data: jax.Array, rhs: jax.Array, transpose: bool = False,
          method: str = "superlu") -> jax.Array:
    """Solve K x = rhs (or K^T x = rhs) for K given as CSC data (nnz,) on the model pattern.

    Works inside jit (host callback for "superlu"). A singular K gives NaN, not an exception.
    """
    if method == "superlu":
        out = jax.ShapeDtypeStruct(rhs.shape, rhs.dtype)
        return jax.pure_callback(_host_superlu(static, transpose), out, data, rhs, vmap_method="sequential")
    if method == "dense":
        return jnp.linalg.solve(_dense(static, data, transpose), rhs)
    raise ValueError(f"unknown linear solver {method!r}; choose one of {LINEAR_SOLVERS}")
