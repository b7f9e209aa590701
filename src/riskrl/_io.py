"""Atomic writes in plain formats: JSON, ``.npz`` (never pickled), Parquet.

Every writer writes a temporary file in the target's folder and renames it over the target,
so a reader never sees half a file and a killed process leaves the old file or none.
Loading never unpickles (``np.load(..., allow_pickle=False)``).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_write_bytes", "write_json", "read_json", "write_npz", "read_npz",
           "write_parquet"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; give the usual file mode
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serialisable")


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    text = json.dumps(obj, indent=2, sort_keys=True, default=_json_default)
    return atomic_write_bytes(path, (text + "\n").encode())


def read_json(path: str | os.PathLike) -> Any:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write numeric arrays to ``.npz`` atomically; object arrays are refused (no pickle)."""
    import io
    import zipfile

    buf = io.BytesIO()
    # (written entry by entry, as np.savez would, but without its keyword arguments: keys
    # such as 'file' or 'allow_pickle' are arrays like any other)
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, value in arrays.items():
            arr = np.asarray(value)
            if arr.dtype.hasobject:  # also structured dtypes with an object field
                raise TypeError(f"write_npz: array {key!r} has dtype {arr.dtype}, which holds "
                                "Python objects and needs pickle.")
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of named arrays (names, dtypes, shapes and bytes, in name order): what a saved
    agent's ``params.json`` records of its ``state.npz``, so that ``load`` can tell an edited
    or mismatched file."""
    import hashlib

    digest = hashlib.sha256()
    for key in sorted(arrays):
        arr = np.asarray(arrays[key])  # (its own shape: 0-d stays 0-d)
        digest.update(f"{key}\0{arr.dtype.str}\0{arr.shape}\0".encode())
        digest.update(np.ascontiguousarray(arr).reshape(-1).view(np.uint8))
    return digest.hexdigest()


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every array of an ``.npz`` file, refusing pickled content."""
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def write_parquet(path: str | os.PathLike, frame: Any) -> Path:
    """Write a pandas DataFrame to Parquet atomically."""
    import io

    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    return atomic_write_bytes(path, buf.getvalue())
