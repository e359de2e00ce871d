"""Atomic writes for run-folder files (temp file in the same folder, then rename).

Every file records the package version that wrote it, so that any stage's output
can be traced back.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import __version__


def _atomic(path: Path, write: Callable[[Path], None], suffix: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + suffix)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        # mkstemp makes the file 0600; a run folder's files should be as readable as any other
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        # JSON has no NaN/inf: an undefined number (e.g. R-hat of a constant trace) is null.
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path | str, obj: dict[str, Any], *, stamp: bool = True) -> Path:
    """Write ``obj`` as indented JSON, atomically; adds ``mergeirl_version`` when ``stamp``."""
    data = _jsonable(obj)
    if stamp and isinstance(data, dict):
        data.setdefault("mergeirl_version", __version__)

    def write(tmp: Path) -> None:
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")

    return _atomic(Path(path), write)


def read_json(path: Path | str) -> dict[str, Any]:
    from mergeirl.errors import InputError

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from None


def save_npz(path: Path | str, **arrays: Any) -> Path:
    """``np.savez_compressed`` atomically, with the package version stored as ``mergeirl_version``."""
    arrays.setdefault("mergeirl_version", np.array(__version__))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    return _atomic(Path(path), write)


def write_parquet(path: Path | str, df: Any, metadata: dict[str, str] | None = None) -> Path:
    """Write a pandas DataFrame to parquet atomically, with the version in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[b"mergeirl_version"] = __version__.encode()
    for k, v in (metadata or {}).items():
        meta[k.encode()] = str(v).encode()
    table = table.replace_schema_metadata(meta)

    def write(tmp: Path) -> None:
        pq.write_table(table, tmp)

    return _atomic(Path(path), write)


def write_text(path: Path | str, text: str) -> Path:
    def write(tmp: Path) -> None:
        tmp.write_text(text)

    return _atomic(Path(path), write)


def write_bytes(path: Path | str, data: bytes) -> Path:
    def write(tmp: Path) -> None:
        tmp.write_bytes(data)

    return _atomic(Path(path), write)
