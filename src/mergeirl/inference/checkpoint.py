"""Checkpoints of streamed inference: the folded state after block k, tied to its configuration.

A checkpoint is one ``.npz`` (written atomically with :func:`mergeirl.io.save_npz`) holding
the state arrays, the number of blocks folded (``blocks_done``) and ``config_hash``, the
SHA-256 of the configuration that produced it (:func:`config_hash`: every setting and every
input array that changes the numbers).  Resuming with another configuration is refused
(:class:`InputError`) unless the caller asks to restart.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl.errors import InputError
from mergeirl.io import save_npz

META_KEYS = ("config_hash", "blocks_done", "mergeirl_version")


def _canonical(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        digest = hashlib.sha256(arr.tobytes()).hexdigest()
        return {"__array__": [str(arr.dtype), list(arr.shape), digest]}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, list | tuple):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        return repr(float(obj))  # exact
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def config_hash(config: dict[str, Any]) -> str:
    """SHA-256 of a configuration (numbers exactly, arrays by dtype, shape and bytes)."""
    text = json.dumps(_canonical(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def save(path: Path | str, chash: str, blocks_done: int, state: dict[str, np.ndarray]) -> Path:
    """Write the state after ``blocks_done`` blocks, atomically."""
    bad = [k for k in state if k in META_KEYS]
    if bad:
        raise ValueError(f"checkpoint: reserved state names {bad}")
    return save_npz(path, config_hash=np.array(chash), blocks_done=np.array(int(blocks_done)),
                    **state)


def load(path: Path | str, chash: str, *, restart: bool = False
         ) -> tuple[int, dict[str, np.ndarray]] | None:
    """(blocks_done, state) of a checkpoint written with ``chash``; None if there is none.

    With ``restart`` an existing checkpoint is deleted and None returned.  A checkpoint of
    another configuration, or one that cannot be read, raises :class:`InputError`.
    """
    path = Path(path)
    if not path.exists():
        return None
    if restart:
        path.unlink()
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: np.array(f[k]) for k in f.files}
    except Exception as exc:  # zipfile/npz errors come in several types
        raise InputError(f"{path}: cannot read checkpoint ({exc}); pass --restart to discard it"
                         ) from None
    if "config_hash" not in data or "blocks_done" not in data:
        raise InputError(f"{path}: not a checkpoint; pass --restart to discard it")
    if str(data["config_hash"]) != chash:
        raise InputError(f"{path}: checkpoint of a different configuration (seed, samples, "
                         "block size, options or data changed); pass --restart to discard it")
    blocks = int(data["blocks_done"])
    state = {k: v for k, v in data.items() if k not in META_KEYS}
    return blocks, state


def remove(path: Path | str) -> None:
    Path(path).unlink(missing_ok=True)
