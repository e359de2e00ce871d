"""The README's stage table says what a user finds: each row's Python name exists, is
callable, and is what the row's ``mergeirl`` sub-command calls."""

from __future__ import annotations

import importlib
import pkgutil
import re
import sys
from pathlib import Path

import pytest

import mergeirl
from mergeirl import cli

README = Path(__file__).resolve().parents[1] / "README.md"
HEADER = "| command | Python | writes |"


def stage_table() -> list[tuple[str, str]]:
    """(command, python name) for every row of the README's stage table."""
    lines = README.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == HEADER)
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        command, python = (re.fullmatch(r"`([^`]+)`", c) for c in cells[:2])
        assert command and python, f"stage-table row without backticked command and name: {line}"
        rows.append((command.group(1).replace("\\|", "|"), python.group(1)))
    return rows


def resolve(name: str):  # type: ignore[no-untyped-def]
    """(module, attribute, object) for a dotted name: the longest importable module prefix."""
    parts = name.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            module = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        obj = module
        for attr in parts[i:-1]:
            obj = getattr(obj, attr)
        return obj, parts[-1], getattr(obj, parts[-1])
    raise ImportError(name)


ROWS = stage_table()


class _Called(Exception):
    """Raised by the recorder standing in for the row's function: the CLI reached it."""


class _OtherStage(Exception):
    """Raised by a stand-in for some other stage function the CLI reached instead."""


class _Recorder:
    """Stands in for a function or a class: calling it, or calling any attribute of it
    (``Predictor.from_run(...)``), records the call and raises ``error``."""

    def __init__(self, name: str, error: type[Exception]) -> None:
        self.name, self.error, self.calls = name, error, []

    def __call__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        self.calls.append((args, kwargs))
        raise self.error(self.name)

    def __getattr__(self, attr: str):  # type: ignore[no-untyped-def]
        if attr.startswith("__"):
            raise AttributeError(attr)
        return self


def _import_all() -> None:
    for info in pkgutil.walk_packages(mergeirl.__path__, "mergeirl."):
        if not info.name.endswith("__main__"):
            importlib.import_module(info.name)


def _stage_functions() -> dict[tuple[str, str], object]:
    """Every ``*_run`` function and every stage-table name, in every loaded package module
    (re-exports included): the places a sub-command could go instead of the row's name.
    The run-folder helpers (``runfolder.require_run``) are no stage and are left alone."""
    wanted = {python.rpartition(".")[2] for _, python in ROWS}
    out = {}
    for modname, module in list(sys.modules.items()):
        if not modname.startswith("mergeirl.") or modname.startswith(("mergeirl.commands", "mergeirl.cli")):
            continue
        for attr, value in list(vars(module).items()):
            if getattr(value, "__module__", "") == "mergeirl.runfolder":
                continue  # run-folder checks and loaders (require_run), not stages
            if callable(value) and (attr.endswith("_run") or attr in wanted):
                out[(modname, attr)] = value
    return out


PLACEHOLDERS = {"DIR": "{tmp}/out", "N": "0", "RUN": "{run}", "INPUT...": "{tmp}/input.txt",
                "FT": "100.0", "FTPS": "0.0", "sumo": "sumo"}  # sumo: the --engine value


def argv_of(command: str, tmp: Path, run: Path) -> list[list[str]]:
    """Minimal argument lists for a row's command: the optional ``[...]`` parts dropped and
    the placeholders filled in; one list per choice of ``[--method a|b]`` where there is one."""
    words = command.split()
    assert words[0] == "mergeirl", command
    required = re.sub(r"\[[^\]]*\]", " ", " ".join(words[1:])).split()
    argv = []
    for w in required:
        if w.startswith("-") or w in cli.COMMANDS and not argv:
            argv.append(w)
        else:
            assert w in PLACEHOLDERS, f"{command}: no test value for placeholder {w}"
            argv.append(PLACEHOLDERS[w].format(tmp=tmp, run=run))
    methods = re.search(r"\[--method ([\w|]+)\]", command)
    if not methods:
        return [argv]
    return [argv] + [argv + ["--method", m] for m in methods.group(1).split("|")]


def test_the_stage_table_is_found_and_names_every_sub_command():
    commands = [c.split()[1] for c, _ in ROWS]
    assert len(ROWS) >= 9
    assert set(cli.COMMANDS) <= set(commands), set(cli.COMMANDS) - set(commands)
    assert all(p.startswith("mergeirl.") for _, p in ROWS)


@pytest.mark.parametrize(("command", "python"), ROWS, ids=[p for _, p in ROWS])
def test_each_named_function_exists_and_is_callable(command, python):
    _, _, obj = resolve(python)
    assert callable(obj), f"{python} (README row `{command}`) is not callable"


@pytest.mark.parametrize(("command", "python"), ROWS, ids=[c.split()[1] for c, _ in ROWS])
def test_the_cli_calls_the_named_function(command, python, shared_run_dir, tmp_path, monkeypatch, capsys):
    name = command.split()[1]
    if name not in cli.COMMANDS:
        pytest.fail(f"README row `{command}`: {name} is not a mergeirl sub-command")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "input.txt").write_text("")
    owner, attr, named = resolve(python)
    _import_all()  # sub-commands import their stage at call time; have every one to patch
    recorder = _Recorder(python, _Called)
    for (modname, other), value in _stage_functions().items():
        # the named object under any module's name counts as it; anything else is a wrong turn
        stand_in = recorder if value is named else _Recorder(f"{modname}.{other}", _OtherStage)
        monkeypatch.setattr(sys.modules[modname], other, stand_in)
    monkeypatch.setattr(owner, attr, recorder)
    for argv in argv_of(command, tmp_path, shared_run_dir):
        recorder.calls.clear()
        code = None
        try:
            code = cli.main(argv)
        except _Called:
            pass
        except _OtherStage as exc:
            pytest.fail(f"`mergeirl {' '.join(argv)}` called {exc}, not {python} as README.md's "
                        "stage table says")
        except SystemExit as exc:
            pytest.fail(f"`mergeirl {' '.join(argv)}` exited {exc.code} before calling {python}: "
                        f"{capsys.readouterr().err}")
        assert recorder.calls, (f"`mergeirl {' '.join(argv)}` returned {code} without calling "
                                f"{python}: {capsys.readouterr().err}")
