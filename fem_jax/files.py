"""Atomic file writes: a reader, or a run resumed after a kill, sees the old file or the new
one, never half of one (results, checkpoints, VTU exports all go through here)."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def atomic_write(path, data: bytes | str) -> Path:
    """Write data (bytes, or str as UTF-8) to path through a temporary file beside it, fsynced,
    then renamed over it, and the folder fsynced (the rename itself survives a power cut); the
    parent folder is created. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return path


def write_json(path, obj, indent: int = 1) -> Path:
    """obj as JSON, written atomically."""
    return atomic_write(path, json.dumps(obj, indent=indent) + "\n")


def keep_compiled_programs(folder, min_compile_s: float = 0.2) -> Path:
    """Keep JAX's compiled programs in folder (JAX's persistent compilation cache, keyed by the
    program, the versions and the flags: a stale entry is never used), for this process and (by
    the environment) the processes it starts; an environment's own choice of folder wins. A
    second run of the same device's programs then skips their compilation. Returns the folder."""
    import jax

    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(folder)))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(min_compile_s))
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
