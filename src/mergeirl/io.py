"""Atomic writes for run-folder files (temp file in the same folder, then rename), and
atomic stages.

Every file records the package version that wrote it, so that any stage's output
can be traced back.

:func:`staging` makes a whole stage atomic: while it is active, every writer of this
module (:func:`write_json`, :func:`save_npz`, :func:`write_parquet`, :func:`write_text`,
:func:`write_bytes`, :func:`write_with` -- the figures and the netCDF file go through them)
that targets a file of the run folder writes it into a hidden staging folder inside the
run folder instead, and :func:`remove` only notes the removal.  On success the files are
moved into place with :func:`os.replace` (after a journal is written, so that a kill
during the moves is finished at the next start); on failure the staging folder is
deleted, so the run folder's files are byte-identical to before.  :func:`current` gives
the file a stage should read (its own staged copy, once it has written one).  A staging
folder left by a killed process is removed (or its journalled commit finished) by
:func:`clean_staging`, which every stage calls when it starts.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import __version__

#: Files written straight into the run folder even while a stage is staged: likelihood
#: weighting's checkpoint exists to survive a killed run (it is resumed by the next one).
UNSTAGED = frozenset({"lw_checkpoint.npz"})
STAGING_PREFIX = ".staging-"
_JOURNAL = ".commit.json"


@dataclass
class Staging:
    """The active stage's staging folder: what it wrote and removed (by file name)."""

    run: Path  # the run folder, resolved
    stage: str
    folder: Path
    written: dict[str, Path] = field(default_factory=dict)
    removed: set[str] = field(default_factory=set)
    # called by write_json for the stage's record file: returns the record to add
    record: tuple[str, Callable[[], dict[str, Any]]] | None = None

    def _folder(self) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True)
        return self.folder

    def owns(self, path: Path) -> bool:
        return path.name not in UNSTAGED and path.parent.resolve() == self.run


_ACTIVE: list[Staging] = []  # one stage at a time per process (a stack for nested calls)


def active() -> Staging | None:
    """The staging of the stage running in this process, if any."""
    return _ACTIVE[-1] if _ACTIVE else None


def _target(path: Path) -> Path:
    st = active()
    if st is None or not st.owns(path):
        return path
    staged = st._folder() / path.name
    st.written[path.name] = staged
    st.removed.discard(path.name)
    return staged


def current(path: Path | str) -> Path:
    """The file to read for ``path``: the active stage's own staged copy once it wrote one."""
    path = Path(path)
    st = active()
    if st is not None and st.owns(path) and path.name in st.written:
        return st.written[path.name]
    return path


def remove(path: Path | str) -> None:
    """Remove a run-folder file (at the commit, when a stage is staged)."""
    path = Path(path)
    st = active()
    if st is not None and st.owns(path):
        staged = st.written.pop(path.name, None)
        if staged is not None:
            staged.unlink(missing_ok=True)
        st.removed.add(path.name)
        return
    path.unlink(missing_ok=True)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # a folder of ours from before a fork/exec with the same pid: stale
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _apply(run: Path, folder: Path, journal: dict[str, Any]) -> None:
    for name in journal.get("written", []):
        src = folder / name
        if src.exists():  # absent: already moved before a kill
            os.replace(src, run / name)
    for name in journal.get("removed", []):
        (run / name).unlink(missing_ok=True)


def clean_staging(run: Path | str) -> list[str]:
    """Remove staging folders left in ``run`` by killed stages (finishing a commit whose
    journal was written); folders of a live process are left alone.  Returns their names."""
    run = Path(run)
    done: list[str] = []
    if not run.is_dir():
        return done
    for folder in run.glob(STAGING_PREFIX + "*"):
        if not folder.is_dir():
            continue
        try:
            pid = int(folder.name.split("-")[-2])
        except (ValueError, IndexError):
            pid = -1
        if pid > 0 and _pid_alive(pid):
            continue
        journal = folder / _JOURNAL
        if journal.exists():
            try:
                _apply(run, folder, json.loads(journal.read_text()))
            except (OSError, ValueError):
                pass  # a damaged journal: the move cannot be finished; drop the rest
        shutil.rmtree(folder, ignore_errors=True)
        done.append(folder.name)
    return done


def _commit(st: Staging) -> None:
    if not st.written and not st.removed:
        return
    run = st.run
    journal = {"written": sorted(st.written), "removed": sorted(st.removed)}
    folder = st._folder()
    tmp = folder / (_JOURNAL + ".tmp")
    tmp.write_text(json.dumps(journal))
    os.replace(tmp, folder / _JOURNAL)  # from here on, a kill is finished by clean_staging
    _apply(run, folder, journal)


@contextmanager
def staging(run: Path | str, stage: str) -> Iterator[Staging]:
    """Make the writes of one stage into ``run`` atomic (see the module docstring).

    Nested use on the same run folder joins the outer stage.
    """
    run_path = Path(run)
    st = active()
    if st is not None and st.run == run_path.resolve():
        yield st
        return
    clean_staging(run_path)
    token = secrets.token_hex(4)
    st = Staging(run=run_path.resolve(), stage=stage,
                 folder=run_path.resolve() / f"{STAGING_PREFIX}{stage}-{os.getpid()}-{token}")
    _ACTIVE.append(st)
    try:
        yield st
        _ACTIVE.pop()
        _commit(st)
    except BaseException:
        if _ACTIVE and _ACTIVE[-1] is st:
            _ACTIVE.pop()
        shutil.rmtree(st.folder, ignore_errors=True)
        raise
    shutil.rmtree(st.folder, ignore_errors=True)


def _atomic(path: Path, write: Callable[[Path], None], suffix: str = "") -> Path:
    path = Path(path)
    final = path
    path = _target(path)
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
    return final


def write_with(path: Path | str, write: Callable[[Path], None]) -> Path:
    """Write ``path`` atomically (and staged) with ``write(tmp_path)``: for writers of other
    libraries (netCDF)."""
    return _atomic(Path(path), write)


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
    st = active()
    if st is not None and st.record is not None and isinstance(data, dict) \
            and Path(path).name == st.record[0] and st.owns(Path(path)):
        # the stage's record file: what it was made from (mergeirl.provenance)
        data["provenance"] = _jsonable(st.record[1]())

    def write(tmp: Path) -> None:
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")

    return _atomic(Path(path), write)


def read_text(path: Path | str, kind: str = "text") -> str:
    """The UTF-8 text of ``path`` (the active stage's own copy once it wrote one); a missing
    file, a folder or undecodable bytes raise InputError naming it and the ``kind`` expected."""
    from mergeirl.errors import InputError

    shown = Path(path)
    path = current(shown)
    if not path.exists():
        raise InputError(f"{shown}: file not found")
    if not path.is_file():
        raise InputError(f"{shown}: not a file (expected {kind})")
    try:
        return path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as exc:
        raise InputError(f"{shown}: cannot read as UTF-8 {kind} text ({exc})") from None


def read_json(path: Path | str) -> dict[str, Any]:
    """A JSON object from ``path`` (the active stage's own copy once it wrote one); a missing
    file, a file that is not JSON text or whose top level is not an object raises
    InputError naming it."""
    from mergeirl.errors import InputError

    shown = Path(path)
    text = read_text(shown, "JSON")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{shown}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise InputError(f"{shown}: not valid JSON (nested too deeply)") from None
    if not isinstance(data, dict):
        raise InputError(f"{shown}: not a JSON object (found {type(data).__name__})")
    return data


def save_npz(path: Path | str, **arrays: Any) -> Path:
    """``np.savez_compressed`` atomically, with the package version stored as ``mergeirl_version``."""
    return _save_npz(Path(path), arrays, np.savez_compressed)


def save_npz_uncompressed(path: Path | str, **arrays: Any) -> Path:
    """:func:`save_npz` without compression (``np.savez``): for draws, which zlib shrinks by a
    tenth at several seconds per hundred megabytes."""
    return _save_npz(Path(path), arrays, np.savez)


def _save_npz(path: Path, arrays: dict[str, Any], save: Any) -> Path:
    arrays.setdefault("mergeirl_version", np.array(__version__))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            save(fh, **arrays)

    return _atomic(path, write)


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
