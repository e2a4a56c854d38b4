"""Linear solves with the tangent operator, swappable by name.

The tangent K is the Hessian of the total potential energy, so it is symmetric; it can be
indefinite (follower pressure, a load step beyond a limit point; an exact-constraint KKT
system would be too). Measured on this 2-core CPU (experiments/bench_fem.py, README):

    backend                           strip 1,080 DOFs   finger 4,887 DOFs
    MKL PARDISO, symmetric indefinite     0.8 ms             12 ms      (numeric factorisation;
                                                                         ordering once per mesh)
    SciPy SuperLU (MMD on A^T + A)        5 ms              140 ms
    dense LU in JAX / Jacobi-CG           50-5,000x slower than a sparse direct solve (DESIGN.md)

so the default, "pardiso", is MKL PARDISO (through pypardiso's ctypes binding) with a
Bunch-Kaufman LDL^T factorisation: the fill-reducing ordering and symbolic analysis are done
once per model and kept; each call is a numeric factorisation plus the back-solves (with two
steps of iterative refinement). "superlu" (general LU with partial pivoting) is the fallback
where MKL is not available (non-x86 machines); "dense" is a JAX-native LU for tests and
accelerators. Host solvers run through `jax.pure_callback` (about 60 us per round trip).
A right-hand side may be a matrix (n, k): one factorisation serves all k columns.
"""
from __future__ import annotations

import threading
import weakref

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .model import ModelStatic

try:  # MKL exists for x86-64 only
    import pypardiso
except (ImportError, OSError):  # pragma: no cover - depends on the platform
    pypardiso = None

LINEAR_SOLVERS = ("pardiso", "superlu", "dense")
DEFAULT_SOLVER = "pardiso" if pypardiso is not None else "superlu"


def csc_matrix(static: ModelStatic, data: np.ndarray) -> sp.csc_matrix:
    """SciPy CSC matrix (n_free, n_free) from tangent data on the model's pattern."""
    n = static.n_free
    return sp.csc_matrix((np.asarray(data), static.indices, static.indptr), shape=(n, n))


def superlu_factor(static: ModelStatic, data: np.ndarray):
    """SuperLU factorisation; the minimum-degree ordering on A^T + A suits the symmetric
    pattern of FEM tangents (fewer fill-ins than the COLAMD default)."""
    return spla.splu(csc_matrix(static, data), permc_spec="MMD_AT_PLUS_A",
                     diag_pivot_thresh=0.1, options=dict(SymmetricMode=True))


class _Pardiso:
    """PARDISO state for one model: the upper triangle of K in CSR (read off the symmetric
    CSC pattern: column c of K is row c of K^T = K), the ordering from the first call."""

    def __init__(self, static: ModelStatic):
        n = static.n_free
        cols = np.repeat(np.arange(n), np.diff(static.indptr))
        self.keep = static.indices >= cols  # as CSR row c, column indices[k] >= c: upper triangle
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[self.keep], minlength=n))])
        self.indices = static.indices[self.keep]
        self.solver = pypardiso.PyPardisoSolver(mtype=-2)
        # MKL's 1-based iparm(i); every input iparm not set here is 0
        self.solver.set_iparm(1, 1)   # use the values below, not MKL's defaults
        self.solver.set_iparm(2, 2)   # nested-dissection (METIS) ordering
        self.solver.set_iparm(8, 0)   # refinement only after perturbed pivots (MKL: then two steps)
        self.solver.set_iparm(10, 8)  # pivot perturbation 1e-8 (symmetric indefinite default)
        self.solver.set_iparm(21, 1)  # Bunch-Kaufman 1x1 and 2x2 pivots (indefinite K)
        self.factored = None  # upper-triangle data of the matrix factorised now
        self.lock = threading.Lock()  # PARDISO's handle is not re-entrant

    def _call(self, A, phase, b):
        self.solver.set_phase(phase)
        return self.solver._call_pardiso(A, b)  # pypardiso's raw phase interface

    def solve(self, data: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """x (n, k) for K x = rhs (n, k); a repeated K (the adjoint or W at a state just
        factorised) reuses the stored factorisation (comparing data costs ~1 % of factoring)."""
        n = len(self.indptr) - 1
        upper = np.ascontiguousarray(data[self.keep], dtype=np.float64)
        A = sp.csr_matrix((upper, self.indices, self.indptr), shape=(n, n))
        b = np.asfortranarray(rhs, dtype=np.float64)
        with self.lock:
            if self.factored is None:
                self.solver._check_A(A)  # sorts indices, sets CSR mode
                self._call(A, 11, b)
            if self.factored is None or not np.array_equal(upper, self.factored):
                self.factored = None
                self._call(A, 22, b)
                self.factored = upper
            return self._call(A, 33, b)


_PARDISO: "weakref.WeakKeyDictionary[ModelStatic, _Pardiso]" = weakref.WeakKeyDictionary()


def _pardiso_for(static: ModelStatic) -> _Pardiso:
    """The model's PARDISO state (ModelStatic hashes by identity, like jit's cache)."""
    if static not in _PARDISO:
        _PARDISO[static] = _Pardiso(static)
    return _PARDISO[static]


def _host_solver(static: ModelStatic, method: str, rhs_ndim: int):
    """Host function for pure_callback with vmap_method="expand_dims": under vmap, data
    (..., nnz) and rhs (..., n[, k]) carry leading batch axes (size 1 where unbatched). One
    factorisation per distinct matrix; all right-hand sides of a matrix in one back-solve."""
    def solve(data, rhs):
        data, rhs = np.asarray(data), np.asarray(rhs)
        base = rhs.shape[rhs.ndim - rhs_ndim:]  # (n,) or (n, k)
        n = base[0]
        batch = np.broadcast_shapes(data.shape[:-1], rhs.shape[:rhs.ndim - rhs_ndim])
        D = data.reshape(-1, data.shape[-1])
        R = np.broadcast_to(rhs, batch + base).reshape((-1, n, int(np.prod(base[1:], dtype=int))))
        if len(D) == 1:  # one matrix (the usual case: a batch of right-hand sides)
            x = _solve_host(static, method, D[0], R.transpose(1, 0, 2).reshape(n, -1))
            x = x.reshape(n, len(R), -1).transpose(1, 0, 2)
        else:
            D = np.broadcast_to(data, batch + data.shape[-1:]).reshape(-1, data.shape[-1])
            x = np.stack([_solve_host(static, method, d, r) for d, r in zip(D, R)])
        return x.reshape(batch + base).astype(rhs.dtype)
    return solve


def _solve_host(static, method, data, rhs):
    """x (n, m) for K x = rhs (n, m), K from CSC data (nnz,)."""
    if not (np.all(np.isfinite(data)) and np.all(np.isfinite(rhs))):
        return np.full_like(rhs, np.nan)  # PARDISO can crash the process on NaN input
    try:
        if method == "pardiso":
            return _pardiso_for(static).solve(data, rhs)
        return superlu_factor(static, data).solve(rhs)
    except (RuntimeError, pypardiso.PyPardisoError if pypardiso else RuntimeError):
        return np.full_like(rhs, np.nan)  # singular: NaN, Newton treats it as a failed step


def _dense(static: ModelStatic, data):
    n = static.n_free
    cols = np.repeat(np.arange(n), np.diff(static.indptr))
    A = jnp.zeros((n, n), data.dtype).at[static.indices, cols].set(data)
    return A


def solve(static: ModelStatic, data: jax.Array, rhs: jax.Array, method: str = DEFAULT_SOLVER) -> jax.Array:
    """Solve K x = rhs for K given as CSC data (nnz,) on the model pattern. K is an energy
    Hessian, hence symmetric: the adjoint solve is the same solve (no transpose variant).

    rhs: (n_free,) or (n_free, k). Works inside jit (host callback for "pardiso" and
    "superlu"). A singular K gives NaN, not an exception.
    """
    if method in ("pardiso", "superlu"):
        if method == "pardiso" and pypardiso is None:
            raise ValueError("linear solver 'pardiso' needs pypardiso with MKL (x86-64); use 'superlu'")
        out = jax.ShapeDtypeStruct(rhs.shape, rhs.dtype)
        return jax.pure_callback(_host_solver(static, method, rhs.ndim), out, data, rhs,
                                 vmap_method="expand_dims")
    if method == "dense":
        return jnp.linalg.solve(_dense(static, data), rhs)
    raise ValueError(f"unknown linear solver {method!r}; choose one of {LINEAR_SOLVERS}")
