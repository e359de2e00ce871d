"""Property-based test of every run-folder loader (issue 17): a damaged, truncated or garbled
``trajectories.parquet``, ``mdp.npz``/``mdp.json``, ``sections.json``, ``summary.json``,
``posterior.npz`` or ``evaluation.json`` is either read or refused with one InputError line
naming it (exit code 2 from the command line); never a traceback."""

from __future__ import annotations

import io as pyio
import json
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers import synthetic_run
from mergeirl import io, provenance
from mergeirl import runfolder as rf
from mergeirl.cli import main as cli_main
from mergeirl.errors import InputError
from mergeirl.inference import infer_run
from mergeirl.predict import Predictor
from mergeirl.sections import sections_run

FILES = (rf.TRAJECTORIES, rf.MDP_NPZ, rf.MDP_JSON, rf.SECTIONS_JSON, rf.SUMMARY_JSON,
         rf.POSTERIOR_NPZ, rf.EVALUATION_JSON)

def fuzz_settings(max_examples: int) -> settings:
    return settings(max_examples=max_examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[bool, Path]:
    """Two small run folders: one whose sections and posterior carry provenance records
    (made by the stages), and the same without records (as written by hand)."""
    base = tmp_path_factory.mktemp("fuzz")
    rec = base / "records"
    rec.mkdir()
    synthetic_run(rec, n_vehicles=20, frames=80, sections=False, posterior=False)
    sections_run(rec, test_level=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        infer_run(rec, method="lw", samples=16, progress=False)
    io.write_json(rec / rf.EVALUATION_JSON, {"heldout": {"model": -1.0}, "config": {}})
    bare = base / "bare"
    shutil.copytree(rec, bare)
    for name in (rf.SECTIONS_JSON, rf.SUMMARY_JSON):
        data = json.loads((bare / name).read_text())
        data.pop("provenance")
        (bare / name).write_text(json.dumps(data))
    return {True: rec, False: bare}


# -- damage ------------------------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                 max_size=4),
    max_leaves=12)


@st.composite
def damaged_bytes(draw: st.DrawFn, data: bytes) -> bytes:
    how = draw(st.sampled_from(["truncate", "overwrite", "garbage", "append", "empty"]))
    if how == "truncate":
        return data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    if how == "overwrite":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
        return bytes(out)
    if how == "garbage":
        return draw(st.binary(min_size=1, max_size=200))
    if how == "append":
        return data + draw(st.binary(min_size=1, max_size=50))
    return b""


@st.composite
def damaged_json(draw: st.DrawFn, data: bytes) -> bytes:
    obj = json.loads(data)
    how = draw(st.sampled_from(["drop", "set", "replace", "nest"]))
    keys = sorted(obj)
    if how == "drop" and keys:
        obj.pop(draw(st.sampled_from(keys)))
    elif how == "set" and keys:
        obj[draw(st.sampled_from(keys))] = draw(json_values)
    elif how == "nest" and keys:  # damage one level down (bounds, settings, statespace, ...)
        key = draw(st.sampled_from(keys))
        inner = obj[key]
        if isinstance(inner, dict) and inner:
            inner[draw(st.sampled_from(sorted(inner)))] = draw(json_values)
        elif isinstance(inner, list) and inner:
            inner[draw(st.integers(0, len(inner) - 1))] = draw(json_values)
        else:
            obj[key] = draw(json_values)
    else:
        obj = draw(json_values)
    return json.dumps(obj).encode()


@st.composite
def damaged_npz(draw: st.DrawFn, data: bytes) -> bytes:
    with np.load(pyio.BytesIO(data)) as f:
        arrays = {k: np.array(f[k]) for k in f.files}
    key = draw(st.sampled_from(sorted(arrays)))
    how = draw(st.sampled_from(["drop", "text", "scalar", "shape", "nan", "negative", "int"]))
    a = arrays[key]
    if how == "drop":
        arrays.pop(key)
    elif how == "text":
        arrays[key] = np.array(["x"] * max(a.size, 1))
    elif how == "scalar":
        arrays[key] = np.array(draw(st.floats(allow_nan=True)))
    elif how == "shape":
        arrays[key] = np.zeros(draw(st.lists(st.integers(0, 4), min_size=1, max_size=4)))
    elif how == "nan" and a.dtype.kind == "f":
        arrays[key] = np.full_like(a, np.nan)
    elif how == "negative" and a.dtype.kind in "fi":
        arrays[key] = -a
    else:
        arrays[key] = np.rint(np.nan_to_num(a.astype(np.float64)) if a.dtype.kind in "fiub"
                              else np.zeros(1)).astype(np.int64)
    buf = pyio.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@st.composite
def damaged_parquet(draw: st.DrawFn, data: bytes) -> bytes:
    df = pd.read_parquet(pyio.BytesIO(data))
    col = draw(st.sampled_from(list(df.columns)))
    how = draw(st.sampled_from(["drop", "text", "nan", "negative", "huge", "empty", "bool"]))
    if how == "drop":
        df = df.drop(columns=[col])
    elif how == "text":
        df[col] = df[col].astype(str)
    elif how == "nan":
        df[col] = np.where(np.arange(len(df)) % 3 == 0, np.nan, df[col].astype(float))
    elif how == "negative":
        df[col] = -df[col] - 1
    elif how == "huge":
        df[col] = df[col] + 10**9
    elif how == "bool":
        df[col] = df[col] > 0
    else:
        df = df.iloc[:0]
    buf = pyio.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


def damage_of(name: str, data: bytes) -> st.SearchStrategy[bytes]:
    structured = {".json": damaged_json, ".npz": damaged_npz, ".parquet": damaged_parquet}
    return damaged_bytes(data) | structured[Path(name).suffix](data)


# -- every loader of each file ---------------------------------------------------------------

LOADERS: dict[str, list[Callable[[Path], Any]]] = {
    rf.TRAJECTORIES: [rf.load_trajectories],
    rf.MDP_NPZ: [rf.load_mdp],
    rf.MDP_JSON: [rf.load_mdp, rf.load_statespace, rf.load_road, Predictor.from_run],
    rf.SECTIONS_JSON: [rf.load_bounds, rf.read_sections, lambda r: provenance.check(r, "infer")],
    rf.SUMMARY_JSON: [rf.read_summary, lambda r: provenance.check(r, "report"),
                      lambda r: provenance.record(r, "infer")],
    rf.POSTERIOR_NPZ: [Predictor.from_run, lambda r: rf.load_npz(r / rf.POSTERIOR_NPZ)],
    rf.EVALUATION_JSON: [rf.read_evaluation],
}

# the cheapest command that reads each file
COMMANDS = {
    rf.TRAJECTORIES: ["infer", "RUN", "--method", "lw", "--samples", "4", "--no-progress"],
    rf.MDP_NPZ: ["infer", "RUN", "--method", "lw", "--samples", "4", "--no-progress"],
    rf.SECTIONS_JSON: ["infer", "RUN", "--method", "lw", "--samples", "4", "--no-progress"],
    rf.MDP_JSON: ["predict", "RUN", "--y", "500", "--gap", "30", "--relvel", "0"],
    rf.SUMMARY_JSON: ["predict", "RUN", "--y", "500", "--gap", "30", "--relvel", "0"],
    rf.POSTERIOR_NPZ: ["predict", "RUN", "--y", "500", "--gap", "30", "--relvel", "0"],
}


def _damaged_copy(src: Path, dst: Path, name: str, data: bytes) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    (dst / name).write_bytes(data)
    return dst


@st.composite
def cases(draw: st.DrawFn, folders: dict[bool, Path], names: tuple[str, ...]
          ) -> tuple[bool, str, bytes]:
    records = draw(st.booleans())
    name = draw(st.sampled_from(names))
    data = draw(damage_of(name, (folders[records] / name).read_bytes()))
    return records, name, data


def test_every_loader_reads_or_refuses_in_one_line(folders, tmp_path) -> None:
    @fuzz_settings(500)
    @given(case=cases(folders, FILES))
    def check(case: tuple[bool, str, bytes]) -> None:
        records, name, data = case
        run = _damaged_copy(folders[records], tmp_path / "run", name, data)
        for load in LOADERS[name]:
            try:
                load(run)
            except InputError as exc:
                msg = str(exc)
                assert "\n" not in msg and msg, msg
                assert name in msg or rf.SECTIONS_JSON in msg or rf.MDP_JSON in msg, msg

    check()


def test_every_damaged_file_is_one_line_and_exit_2_from_the_command(folders, tmp_path,
                                                                    capsys) -> None:
    @fuzz_settings(150)
    @given(case=cases(folders, tuple(COMMANDS)))
    def check(case: tuple[bool, str, bytes]) -> None:
        records, name, data = case
        run = _damaged_copy(folders[records], tmp_path / "run", name, data)
        capsys.readouterr()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = cli_main([str(run) if a == "RUN" else a for a in COMMANDS[name]])
        err = capsys.readouterr().err.strip()
        assert rc in (0, 2), err  # 1 would be an internal error: a loader let a bug through
        if rc == 2:
            assert len(err.splitlines()) == 1 and "Traceback" not in err, err

    check()
