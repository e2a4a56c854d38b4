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
