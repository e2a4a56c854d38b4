#!/usr/bin/env bash
# Build the isolated benchmark-only environment for jax-fem in .jaxfem-venv.
#
# jax-fem is used only as a timing/accuracy comparison for fem_jax, so it lives
# in its own venv and never touches the project's .venv.  The jax-fem wheel
# declares no dependencies although it imports pyfiglet, basix, gmsh, meshio
# and petsc4py at import time, so they are listed here explicitly.
#
# Idempotent: apt packages are installed only when missing, the venv is reused,
# pip skips what is already satisfied, and the slow PETSc + petsc4py source
# build (~10 min on 2 cores) is skipped once petsc4py imports.  To change the
# PETSc version, delete the venv first.
#
# Usage: bash experiments/jaxfem/setup_env.sh     (from anywhere)
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="${JAXFEM_VENV:-$REPO_ROOT/.jaxfem-venv}"
PYTHON="${PYTHON:-python3}"

# Versions known to work together here; override through the environment.
JAXFEM_VERSION="${JAXFEM_VERSION:-0.0.11}"
JAX_SPEC="${JAX_SPEC:-jax==0.10.2}"
PETSC4PY_SPEC="${PETSC4PY_SPEC:-petsc4py==3.26.1}"
PETSC_SPEC="${PETSC_SPEC:-petsc==3.26.1}"

log() { echo "[setup_env $(date +%H:%M:%S)] $*"; }
start=$(date +%s)

# --- system libraries -------------------------------------------------------
# BLAS/LAPACK for the PETSc source build; the X/GL libraries are runtime deps
# of the gmsh wheel's libgmsh.so (jax_fem.generate_mesh imports gmsh).
APT_PKGS=(build-essential libblas-dev liblapack-dev
          libglu1-mesa libxcursor1 libxft2 libxinerama1 libxrender1 libxext6)
missing=()
for p in "${APT_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  log "apt-get install: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
else
  log "apt packages already present"
fi

# --- venv -------------------------------------------------------------------
if [ ! -x "$VENV/bin/python" ]; then
  log "creating venv $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip)
"${PIP[@]}" install -q --upgrade pip setuptools wheel

# --- binary-wheel deps ---------------------------------------------------------
# Pinned to the set this script was verified with (jax-fem itself pins none).
WHEEL_DEPS=("$JAX_SPEC" numpy==2.4.6 scipy==1.17.1 fenics-basix==0.11.0
            gmsh==4.15.2 meshio==5.3.5 pyfiglet==1.0.4)
log "installing ${WHEEL_DEPS[*]}"
"${PIP[@]}" install -q "${WHEEL_DEPS[@]}"

# --- PETSc + petsc4py (source build) ----------------------------------------
# jax_fem.solver does `from petsc4py import PETSc` unconditionally, even though
# the benchmark uses the SciPy direct solver.  There is no binary wheel, so
# PETSc is configured against the system reference BLAS/LAPACK, without
# Fortran, and without MPI when no MPI compiler exists (MPIUNI is enough).
if "$VENV/bin/python" -c "import petsc4py.PETSc" 2>/dev/null; then
  log "petsc4py already importable"
else
  LIBDIR="/usr/lib/$(gcc -print-multiarch 2>/dev/null || echo x86_64-linux-gnu)"
  LAPACK="$LIBDIR/liblapack.so"; BLAS="$LIBDIR/libblas.so"
  [ -e "$BLAS" ] && [ -e "$LAPACK" ] || { echo "BLAS/LAPACK not found in $LIBDIR" >&2; exit 1; }
  opts="--with-blaslapack-lib=[$LAPACK,$BLAS] --with-fc=0"
  command -v mpicc >/dev/null || opts="$opts --with-mpi=0"
  export PETSC_CONFIGURE_OPTIONS="${PETSC_CONFIGURE_OPTIONS:-$opts}"
  log "building $PETSC_SPEC + $PETSC4PY_SPEC from source (several minutes)"
  log "PETSC_CONFIGURE_OPTIONS=$PETSC_CONFIGURE_OPTIONS"
  # PETSc is installed first so that the non-isolated petsc4py build finds
  # it and a failure points clearly at one of the two steps.
  BUILD_LOG="$VENV/petsc-build.log"
  log "full build log: $BUILD_LOG"
  if ! "${PIP[@]}" install -v cython "$PETSC_SPEC" >"$BUILD_LOG" 2>&1; then
    tail -40 "$BUILD_LOG" >&2; echo "PETSc build failed" >&2; exit 1
  fi
  log "PETSc built; building petsc4py"
  if ! "${PIP[@]}" install -v --no-build-isolation "$PETSC4PY_SPEC" >>"$BUILD_LOG" 2>&1; then
    tail -40 "$BUILD_LOG" >&2; echo "petsc4py build failed" >&2; exit 1
  fi
fi

# --- jax-fem itself -----------------------------------------------------------
log "installing jax-fem==$JAXFEM_VERSION (no deps: its wheel declares none)"
"${PIP[@]}" install -q --no-deps "jax-fem==$JAXFEM_VERSION"

log "import check"
"$VENV/bin/python" - <<'PY'
import contextlib, io, importlib.metadata as md
with contextlib.redirect_stdout(io.StringIO()):   # jax_fem prints a banner
    import jax_fem.solver, jax_fem.problem, jax_fem.generate_mesh  # noqa: F401
for p in ("jax-fem", "jax", "jaxlib", "scipy", "numpy", "fenics-basix",
          "gmsh", "meshio", "petsc4py", "petsc"):
    try:
        print(f"  {p}=={md.version(p)}")
    except md.PackageNotFoundError:
        print(f"  {p}: not installed")
PY
log "done in $(( $(date +%s) - start )) s; python: $VENV/bin/python"
