"""The run configuration: one TOML file whose defaults are the thesis's settings (its state
space, transition samples, section thresholds, prior and sampler), with the structured
reward model (``infer.model = "structured"``; ``"thesis"`` for the thesis's).

Tables (each optional in a user's file; a missing key takes its default), one per stage,
each the TOML form of that stage's options record (:mod:`mergeirl.options`), the single
source of its defaults, its command-line flags and its validation:

* ``[extract]`` -- :class:`~mergeirl.extract.ExtractOptions`: reading NGSIM and building
  the MDP (Ch. 2): lane 6 of I-80, the thesis's state space, 1000 samples per (state,
  action) for the transition model (Fig 2.5), discount 0.99.
* ``[sections]`` -- :class:`~mergeirl.sections.SectionsOptions`: split-and-merge
  clustering (Ch. 3): atoms of 2.5 ft, epsilon 0.2, delta 0.32.
* ``[infer]`` -- :class:`~mergeirl.inference.options.InferOptions`: the model
  (``structured`` by default, ``thesis``), the method (``mcmc``, NUTS, by default; ``lw``
  the thesis's likelihood weighting, which fits the thesis's model) and the seed, with one
  sub-table per method and model, ``[infer.lw]`` (500,000 prior samples, likelihood
  divided by N_m: Figs 4.4-4.6), ``[infer.mcmc]`` (the thesis's model by NUTS) and
  ``[infer.structured]``.
* ``[evaluate]`` -- :class:`~mergeirl.evaluate.EvaluateOptions`: the held-out split (a
  fifth of the vehicles, seeded) and an optional ``truth`` file (a simulator's
  ``truth.json``).
* ``[report]`` -- :class:`~mergeirl.report.ReportOptions`: figure resolution.

TOML has no null: ``"auto"`` (``sections.min_support``, ``workers``) and ``""``
(``scheduler``, ``truth``) mean "not set", passed to the stages as None.
:func:`load_config` validates every key, type and range through the records, naming the
offending key (``sections.epsilon``) in its error, so a configuration that loads also
runs; :func:`write_config` writes the resolved config (a tiny TOML writer that
:mod:`tomllib` reads back).
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mergeirl.errors import InputError
from mergeirl.evaluate import EvaluateOptions
from mergeirl.extract import ExtractOptions
from mergeirl.inference.options import METHODS, InferOptions
from mergeirl.io import write_text
from mergeirl.options import Options, option
from mergeirl.report import ReportOptions
from mergeirl.sections import SectionsOptions

__all__ = ["Config", "DEFAULTS", "METHODS", "RECORDS", "defaults", "infer_options",
           "load_config", "set_seed", "stage_options", "stage_record", "to_toml",
           "write_config"]


@dataclass(frozen=True)
class Config(Options):
    """The whole run configuration: one options record per stage (one TOML table each)."""

    TABLE = ""

    extract: ExtractOptions = option(ExtractOptions(), cli=False,
                                     help="NGSIM files -> trajectories and the MDP")
    sections: SectionsOptions = option(SectionsOptions(), cli=False,
                                       help="the task sections along the road")
    infer: InferOptions = option(InferOptions(), cli=False,
                                 help="the posterior over rewards and policies")
    evaluate: EvaluateOptions = option(EvaluateOptions(), cli=False,
                                       help="held-out scores")
    report: ReportOptions = option(ReportOptions(), cli=False, help="the HTML report")


#: The record of each table.
RECORDS: dict[str, type[Options]] = Config.nested()

#: The tables whose ``seed`` :func:`set_seed` sets.
SEEDED = ("extract", "sections", "infer", "evaluate")

# The defaults, in TOML form: the records' defaults.
DEFAULTS: dict[str, Any] = Config().to_table()


def defaults() -> dict[str, Any]:
    """A fresh copy of the defaults (:data:`DEFAULTS`)."""
    return copy.deepcopy(DEFAULTS)


def _dotted(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``{"infer.method": "lw"}`` -> ``{"infer": {"method": "lw"}}``; nested dicts pass through."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = str(key).split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise InputError(f"{key}: conflicting override")
        if isinstance(value, Mapping) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]].update(value)
        else:
            node[parts[-1]] = value
    return out


def _record(cfg: Mapping[str, Any]) -> Config:
    """The validated :class:`Config` of a (TOML-form) configuration dict."""
    return Config.from_table(cfg, where="")


def load_config(path: Path | str | None = None, overrides: Mapping[str, Any] | None = None,
                *, base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The resolved configuration: defaults, then ``base`` (nested tables, e.g. the demo's
    settings), then the TOML file at ``path``, then ``overrides``.

    ``overrides`` maps dotted keys (``"infer.method"``) or tables to values; ``None`` values
    are ignored (an option the user did not give).  Unknown keys, wrong types and
    out-of-range values raise :class:`InputError` naming the key (prefixed with the file's
    path for a key of the file).  Returns the TOML form (``"auto"``/``""`` for unset
    values) as a nested dict; :func:`stage_record` gives a table's record.
    """
    cfg = Config() if base is None else Config.from_table(copy.deepcopy(dict(base)), where="")
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: config file not found")
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: not valid TOML ({exc})") from None
        try:
            cfg = Config.from_table(data, where="", base=cfg)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
    if overrides:
        given = _dotted({k: v for k, v in overrides.items() if v is not None})
        cfg = Config.from_table(given, where="", base=cfg)
    return cfg.to_table()


def set_seed(cfg: dict[str, Any], seed: int, *, name: str = "seed") -> dict[str, Any]:
    """Set every stage's seed to ``seed`` (the ``--seed`` of ``run`` and ``demo``), in place.

    A seed no stage takes (negative, not an integer) raises InputError naming ``name``.
    """
    for table in SEEDED:
        RECORDS[table].make({"seed": seed}, label=lambda _key: name)
    for table in SEEDED:
        cfg[table]["seed"] = seed
    return cfg


def stage_record(cfg: Mapping[str, Any], table: str) -> Options:
    """The options record of one table of a resolved config (validated again: the dict
    may have been changed since it was loaded)."""
    if table not in RECORDS:
        raise InputError(f"{table}: unknown table (known: {', '.join(RECORDS)})")
    return RECORDS[table].from_table(cfg.get(table, {}), table)


def stage_options(cfg: Mapping[str, Any], table: str) -> dict[str, Any]:
    """Keyword options for a stage from one table: unset values become None, sub-tables
    (``infer.lw``, ``infer.mcmc``) dropped."""
    return {k: v for k, v in stage_record(cfg, table).to_dict().items()
            if not isinstance(v, dict)}


def infer_options(cfg: Mapping[str, Any], method: str | None = None) -> tuple[str, dict[str, Any]]:
    """(method, options) for :func:`mergeirl.inference.fit` / ``infer_run`` from ``[infer]``:
    ``seed`` and the fields of the method's record (:mod:`mergeirl.inference.options`)."""
    record = stage_record(cfg, "infer")
    assert isinstance(record, InferOptions)
    if method is not None:
        record = InferOptions.make({"method": method}, base=record)
    return record.method, {"model": record.model, "seed": record.seed,
                           **record.method_options().to_dict()}


# -- a tiny TOML writer (values: bool, int, float, str; nested tables) ----------------------------

def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(ch in text for ch in ".en") else text + ".0"
    if isinstance(value, str):
        # JSON's escapes (\" \\ \n \t \uXXXX) are all valid in a TOML basic string.
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_table(prefix: str, table: Mapping[str, Any], lines: list[str]) -> None:
    scalars = [(k, v) for k, v in table.items() if not isinstance(v, Mapping)]
    tables = [(k, v) for k, v in table.items() if isinstance(v, Mapping)]
    if prefix and (scalars or not tables):
        lines.append(f"[{prefix}]")
    for key, value in scalars:
        lines.append(f"{key} = {_toml_value(value)}")
    if prefix and (scalars or not tables):
        lines.append("")
    for key, value in tables:
        _toml_table(f"{prefix}.{key}" if prefix else key, value, lines)


def to_toml(cfg: Mapping[str, Any]) -> str:
    """TOML text of a nested dict of bools, ints, floats, strings and lists."""
    lines: list[str] = []
    _toml_table("", cfg, lines)
    return "\n".join(lines).rstrip("\n") + "\n"


def write_config(path: Path | str, cfg: Mapping[str, Any]) -> Path:
    """Write the resolved config as TOML (atomically), with a header naming the package
    version; the config is validated first, so a bad option leaves no file behind."""
    from mergeirl import __version__

    _record(cfg)

    header = f"# mergeirl {__version__}: the resolved configuration of this run\n\n"
    return write_text(path, header + to_toml(cfg))
