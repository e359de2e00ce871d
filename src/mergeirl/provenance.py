"""What every run-folder file was made from, and atomic stages (docs/design.md, "Provenance").

Each stage records, under ``provenance`` in its JSON (``extract.json``, ``sections.json``,
``summary.json``, ``evaluation.json``, ``report.json``), what it was made from:

* ``inputs``: the content hash (BLAKE2b) of every run-folder file it read, null for a file
  that was absent (``sections.json`` before sections were found);
* ``sources``: files from outside the run folder (the NGSIM files of extract, the truth file
  of evaluate) with their path, size, modification time and hash;
* ``outputs``: the hash of every other file it wrote (``trajectories.parquet``,
  ``posterior.npz``, the report's PNGs, ...);
* ``settings``: the stage's resolved options (:data:`SETTINGS`), the ones that change what
  it writes.

Before a stage reads, :func:`check` compares the records of the files it is about to read
with the files as they are: a file that is not the one its stage wrote, or that was made
from other inputs (another extract, other sections, another posterior), is refused with one
line naming the stages to re-run.  A file without a record (written by hand, or by a
version before provenance) is not checked.  :func:`up_to_date` is the make-like test of
``mergeirl run``: a stage whose outputs exist and whose recorded inputs, sources and
settings match is skipped.

:func:`stage` wraps a stage's run-folder function: it cleans staging folders left by a
killed stage, checks its inputs, runs it inside :func:`mergeirl.io.staging` (every write
goes to a staging folder, moved into place only when the stage succeeds) and adds the
record to its JSON.  Hashes are cached per (file, size, modification time) within a
process, so each file is read for hashing once; an NGSIM file is hashed once by extract
and its hash reused by ``run`` while its size and modification time are unchanged.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

from mergeirl import io
from mergeirl import runfolder as rf
from mergeirl.errors import InputError

P = ParamSpec("P")
R = TypeVar("R")

REPORT_JSON = "report.json"
STAGES = ("extract", "sections", "infer", "evaluate", "report")

#: The JSON file of each stage that holds its record.
RECORD_FILE = {"extract": rf.EXTRACT_JSON, "sections": rf.SECTIONS_JSON,
               "infer": rf.SUMMARY_JSON, "evaluate": rf.EVALUATION_JSON,
               "report": REPORT_JSON}

_EXTRACTED = (rf.TRAJECTORIES, rf.MDP_NPZ, rf.MDP_JSON)

#: The run-folder files each stage (and predict) reads.
READS: dict[str, tuple[str, ...]] = {
    "extract": (),
    "sections": _EXTRACTED,
    "infer": (*_EXTRACTED, rf.SECTIONS_JSON),
    "evaluate": (*_EXTRACTED, rf.SECTIONS_JSON, rf.SUMMARY_JSON),
    "report": (*_EXTRACTED, rf.EXTRACT_JSON, rf.SECTIONS_JSON, rf.SUMMARY_JSON,
               rf.POSTERIOR_NPZ, rf.POSTERIOR_NC, rf.EVALUATION_JSON, rf.CONFIG_TOML),
    "predict": (rf.POSTERIOR_NPZ, rf.MDP_JSON, rf.SECTIONS_JSON),
}

#: The stage that writes each run-folder file.
PRODUCER = {rf.TRAJECTORIES: "extract", rf.MDP_NPZ: "extract", rf.MDP_JSON: "extract",
            rf.EXTRACT_JSON: "extract", rf.SECTIONS_JSON: "sections",
            rf.SUMMARY_JSON: "infer", rf.POSTERIOR_NPZ: "infer", rf.POSTERIOR_NC: "infer",
            rf.EVALUATION_JSON: "evaluate"}

#: The file that stands for a stage's results in messages.
MAIN = {"extract": rf.TRAJECTORIES, "sections": rf.SECTIONS_JSON, "infer": rf.POSTERIOR_NPZ,
        "evaluate": rf.EVALUATION_JSON, "report": rf.REPORT_HTML}

# what a changed input means, in the words of the refusal
_WHAT = {"extract": "another extract", "sections": "other sections",
         "infer": "another posterior", "evaluate": "another evaluation"}

_CHUNK = 1 << 20
_cache: dict[tuple[str, int, int, int], str] = {}


# -- hashing --------------------------------------------------------------------------------

def file_digest(path: Path | str) -> str:
    """``blake2b:<hex>`` of a file's bytes, streamed (cached per path, size and mtime)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
    hit = _cache.get(key)
    if hit is not None:
        return hit
    with open(path, "rb") as fh:
        digest = "blake2b:" + hashlib.file_digest(fh, lambda: hashlib.blake2b(digest_size=32)).hexdigest()
    _cache[key] = digest
    return digest


def digest_or_none(path: Path) -> str | None:
    """The hash of ``path`` (the active stage's own copy once written), None when absent."""
    path = io.current(path)
    return file_digest(path) if path.is_file() else None


def source(path: Path | str, known: Iterable[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """The record of a file from outside the run folder: path, size, mtime and hash.  The
    hash of a ``known`` record of the same path, size and mtime is reused (not re-read)."""
    p = Path(path).resolve()
    st = p.stat()
    rec = {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    for k in known:
        if isinstance(k, Mapping) and all(k.get(f) == rec[f] for f in rec) \
                and isinstance(k.get("digest"), str):
            return {**rec, "digest": k["digest"]}
    return {**rec, "digest": file_digest(p)}


def normal(obj: Any) -> Any:
    """The JSON form of ``obj`` (what a record stores, so that records compare equal)."""
    return json.loads(json.dumps(io._jsonable(obj), sort_keys=True))


# -- records --------------------------------------------------------------------------------

def record(run: Path, stage: str) -> dict[str, Any] | None:
    """The provenance record of ``stage`` in ``run`` (None: no record file, or no record)."""
    path = run / RECORD_FILE[stage]
    if not io.current(path).exists():
        return None
    rec = io.read_json(path).get("provenance")
    if rec is None:
        return None
    if not (isinstance(rec, dict) and isinstance(rec.get("inputs", {}), dict)
            and isinstance(rec.get("outputs", {}), dict)):
        raise InputError(f"{path}: damaged 'provenance' record (re-run `mergeirl {stage}`)")
    return rec


def _model_files(run: Path) -> list[str]:
    return sorted(p.name for p in run.glob(f"{rf.MODEL_POSTERIOR_PREFIX}*.npz"))


def reads(run: Path, stage: str) -> list[str]:
    names = list(READS[stage])
    if stage == "report":
        names += _model_files(run)
    return names


def _changed(name: str, recorded: Any, now: str | None) -> str:
    what = _WHAT.get(PRODUCER.get(name, ""), f"another {name}")
    if name == rf.SECTIONS_JSON and recorded is None:
        return "the whole road as one section (sections.json was written after it)"
    if now is None:
        return f"a {name} that is no longer there"
    return what


def check(run: Path | str, stage: str) -> dict[str, str | None]:
    """Refuse (InputError, one line naming the stages to re-run) when a run-folder file
    that ``stage`` reads is not what its stage wrote or was made from other inputs; return
    the hashes of the files ``stage`` reads (null: absent), for its record."""
    run = Path(run)
    names = reads(run, stage)
    now: dict[str, str | None] = {n: digest_or_none(run / n) for n in names}

    def current(name: str) -> str | None:
        if name not in now:
            now[name] = digest_or_none(run / name)
        return now[name]

    stale: list[tuple[str, str]] = []  # (stage to re-run, why)
    producers = [p for p in STAGES if any(PRODUCER.get(n) == p for n in names)]
    for prod in producers:
        rec = record(run, prod)
        if rec is None:
            continue
        outputs = rec.get("outputs", {})
        why = None
        for n in names:
            if PRODUCER.get(n) == prod and n in outputs and now[n] is not None \
                    and now[n] != outputs[n]:
                why = (f"{run / n} is not the file `mergeirl {prod}` wrote (it changed since): "
                       f"re-run")
                break
        if why is None:
            for n, d in rec.get("inputs", {}).items():
                if current(n) != d:
                    shown = MAIN[prod]
                    why = f"{run / shown} was made from {_changed(n, d, current(n))}: re-run"
                    break
        if why is not None:
            stale.append((prod, why))
    if stage == "report":
        rec = record(run, "infer")
        models = (rec or {}).get("models") or {}
        fitted = ((rec or {}).get("settings") or {}).get("model")
        for name in _model_files(run):
            entry = models.get(name)
            if name == f"{rf.MODEL_POSTERIOR_PREFIX}{fitted}.npz" and any(
                    p == "infer" for p, _ in stale):
                continue  # re-running infer remakes it
            if not isinstance(entry, dict) or entry.get("digest") != now.get(name):
                continue  # placed by the user, or from a version without records: unchecked
            for n, d in (entry.get("inputs") or {}).items():
                if current(n) != d:
                    model = name.removeprefix(rf.MODEL_POSTERIOR_PREFIX).removesuffix(".npz")
                    stale.append((f"infer --model {model}",
                                  f"{run / name} was made from {_changed(n, d, current(n))}: "
                                  f"re-run (or delete it)"))
                    break
    if stale:
        todo = list(dict.fromkeys(p for p, _ in stale))
        if stage in STAGES:  # the stage itself comes after the ones it needs
            todo = [p for p in todo if p.split()[0] != stage]
        then = ", then ".join(f"`mergeirl {p}`" for p in todo)
        raise InputError(f"{stale[0][1]} {then}")
    return {n: d for n, d in now.items() if n in names and not n.startswith(
        rf.MODEL_POSTERIOR_PREFIX)}


# -- settings of each stage, from the arguments of its run-folder function ------------------

def _extract_settings(inputs: Any, run: Any, *, options: Any = None, progress: bool = True,
                      **overrides: Any) -> dict[str, Any]:
    from mergeirl.statespace import StateSpace
    from mergeirl.statespace import get as get_statespace

    ExtractOptions = RECORDS["extract"]
    over = dict(overrides)
    space = over.pop("statespace", None) if isinstance(over.get("statespace"), StateSpace) else None
    if isinstance(over.get("statespace"), Path):
        over["statespace"] = str(over["statespace"])
    opts = ExtractOptions.make(over, label=str, base=options or ExtractOptions())
    ss = space if space is not None else get_statespace(opts.statespace)
    values = opts.to_dict()
    values.pop("statespace")  # a file's name says nothing; its bins are recorded
    return {"options": values, "statespace": ss.to_dict() | {"name": None}}


def _sections_settings(run: Any, *, options: Any = None, road: Any = None,
                       progress: bool = False, **overrides: Any) -> dict[str, Any]:
    SectionsOptions = RECORDS["sections"]
    opts = SectionsOptions.make(overrides, label=str, base=options or SectionsOptions())
    # None: the road window of mdp.json, an input whose hash is recorded
    return {"options": opts.to_dict(),
            "road": None if road is None else [float(road[0]), float(road[1])]}


def _infer_settings(run: Any, options: Any = None, *, progress: bool = True,
                    restart: bool = False, **overrides: Any) -> dict[str, Any]:
    resolve = RECORDS["infer"]
    opts = resolve(options, **dict(overrides))
    return {"model": opts.model, "method": opts.method, "seed": opts.seed,
            opts.table: opts.method_options().to_dict()}


def _evaluate_settings(run: Any, *, options: Any = None, method: str | None = None,
                       progress: bool = True, fit_seed: int | None = None,
                       keep_sections: bool = False, **overrides: Any) -> dict[str, Any]:
    from dataclasses import fields

    EvaluateOptions = RECORDS["evaluate"]
    names = {f.name for f in fields(EvaluateOptions)}
    given = {k: (str(v) if isinstance(v, Path) else v) for k, v in overrides.items() if k in names}
    opts = EvaluateOptions.make(given, label=str, base=options or EvaluateOptions())
    values = opts.to_dict()
    values.pop("truth")  # recorded as a source, by content
    fit = {k: v for k, v in overrides.items() if k not in names and k != "progress"}
    return {"options": values, "method": method, "fit_seed": fit_seed,
            "keep_sections": bool(keep_sections), "fit": fit}


def _report_settings(run: Any, *, options: Any = None, progress: bool = True,
                     **overrides: Any) -> dict[str, Any]:
    ReportOptions = RECORDS["report"]
    return {"options": ReportOptions.make(overrides, label=str,
                                          base=options or ReportOptions()).to_dict()}


#: each stage's option record (infer: ``mergeirl.inference.resolve``), set by :func:`stage`
RECORDS: dict[str, Any] = {}

#: ``SETTINGS[stage](*args, **kwargs)``: the settings a call of the stage's run-folder
#: function records (validated as the stage validates them).
SETTINGS: dict[str, Callable[..., dict[str, Any]]] = {
    "extract": _extract_settings, "sections": _sections_settings, "infer": _infer_settings,
    "evaluate": _evaluate_settings, "report": _report_settings}


def _sources(stage: str, args: tuple[Any, ...], kwargs: dict[str, Any],
             known: Iterable[Mapping[str, Any]] = ()) -> list[dict[str, Any]]:
    """The outside files a call reads (existing ones; the stage itself refuses the rest)."""
    if stage == "extract":
        inputs = args[0] if args else kwargs.get("inputs")
        files = [inputs] if isinstance(inputs, str | Path) else list(inputs or [])
    elif stage == "evaluate":
        truth = kwargs.get("truth")
        opts = kwargs.get("options")
        if truth is None and opts is not None:
            truth = getattr(opts, "truth", None)
        files = [truth] if truth is not None else []
    else:
        return []
    return [source(f, known) for f in files if Path(f).is_file()]


def _run_arg(stage: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Path:
    k = 1 if stage == "extract" else 0
    return Path(args[k] if len(args) > k else kwargs["run"])


def _outputs(st: io.Staging, stage: str) -> dict[str, str]:
    return {n: file_digest(p) for n, p in sorted(st.written.items())
            if n != RECORD_FILE[stage] and p.is_file()}


def stage(name: str, options: Any) -> Callable[[Callable[P, R]], Callable[P, R]]:
    """Decorator of a stage's run-folder function: clean, check, stage, record (see the
    module docstring).  The function's first argument after extract's ``inputs`` is the
    run folder.  ``options`` is the stage's option record (infer: its ``resolve``), which
    :data:`SETTINGS` validates a call's settings with (registered here, so that this module
    imports no stage)."""
    RECORDS[name] = options

    def wrap(fn: Callable[P, R]) -> Callable[P, R]:
        @functools.wraps(fn)
        def run_stage(*args: P.args, **kwargs: P.kwargs) -> R:
            run = _run_arg(name, tuple(args), dict(kwargs))
            if run.exists() and not run.is_dir():
                return fn(*args, **kwargs)  # the stage's own one-line refusal
            settings = normal(SETTINGS[name](*args, **kwargs))
            outer = io.active()
            if outer is not None and outer.run == run.resolve():
                return fn(*args, **kwargs)  # called by another stage: its record covers it
            with io.staging(run, name) as st:
                inputs = check(run, name) if run.is_dir() else {}
                old = record(run, name) if run.is_dir() else None
                sources = _sources(name, tuple(args), dict(kwargs),
                                   (old or {}).get("sources") or [])

                def make_record() -> dict[str, Any]:
                    rec: dict[str, Any] = {"stage": name, "inputs": inputs,
                                           "sources": sources, "outputs": _outputs(st, name),
                                           "settings": settings}
                    if name == "infer":
                        rec["models"] = _models(run, old, inputs, rec["outputs"])
                    return rec

                st.record = (RECORD_FILE[name], make_record)
                out = fn(*args, **kwargs)
                if name == "report":
                    io.write_json(run / REPORT_JSON, {"stage": "report"})
            return out

        return run_stage

    return wrap


def _models(run: Path, old: dict[str, Any] | None, inputs: Mapping[str, Any],
            outputs: Mapping[str, str]) -> dict[str, Any]:
    """Records of the ``posterior_model-NAME.npz`` files: this fit's, and the earlier ones
    still in the folder unchanged (so that the report can tell a stale one)."""
    models: dict[str, Any] = {}
    for n, entry in ((old or {}).get("models") or {}).items():
        if isinstance(entry, dict) and (run / n).is_file() \
                and entry.get("digest") == file_digest(run / n):
            models[n] = entry
    for n, d in outputs.items():
        if n.startswith(rf.MODEL_POSTERIOR_PREFIX):
            models[n] = {"digest": d, "inputs": dict(inputs)}
    return models


# -- make ------------------------------------------------------------------------------------

def up_to_date(run: Path | str, name: str, *args: Any, **kwargs: Any) -> bool:
    """Whether a call ``stage(*args, **kwargs)`` would remake what ``run`` already holds:
    the stage's record exists, its outputs are there unchanged, and its recorded inputs,
    sources and settings are those of this call (``mergeirl run``'s make-like test)."""
    run = Path(run)
    if not run.is_dir():
        return False
    try:
        rec = record(run, name)
        if rec is None:
            return False
        if rec.get("settings") != normal(SETTINGS[name](*args, **kwargs)):
            return False
        for n, d in rec.get("outputs", {}).items():
            if digest_or_none(run / n) != d:
                return False
        for n, d in rec.get("inputs", {}).items():
            if digest_or_none(run / n) != d:
                return False
        old = rec.get("sources") or []
        now = _sources(name, args, kwargs, old)
        return [s.get("digest") for s in now] == [s.get("digest") for s in old if isinstance(s, dict)]
    except InputError:
        return False  # a damaged record: remake it
