"""The run configuration: one TOML file whose every default is the thesis's.

Tables (each optional in a user's file; a missing key takes its default):

* ``[extract]`` -- reading NGSIM and building the MDP (Ch. 2): lane 6 of I-80, the thesis's
  state space, 1000 samples per (state, action) for the transition model (Fig 2.5),
  discount 0.99.
* ``[sections]`` -- split-and-merge clustering (Ch. 3): atoms of 2.5 ft, epsilon 0.2,
  delta 0.32.
* ``[infer]`` -- the method (``mcmc``, NUTS over log-Gamma rewards, by default; ``lw`` the
  thesis's likelihood weighting) and the seed, with one sub-table per method,
  ``[infer.lw]`` (500,000 prior samples, likelihood divided by N_m: Figs 4.4-4.6) and
  ``[infer.mcmc]``.
* ``[evaluate]`` -- the held-out split (a fifth of the vehicles, seeded) and an optional
  ``truth`` file (a simulator's ``truth.json``).
* ``[report]`` -- figure resolution.

TOML has no null: ``"auto"`` (``sections.min_support``, ``workers``) and ``""``
(``scheduler``, ``truth``) mean "not set", passed to the stages as None.  :func:`load_config` validates every key and type and names the offending key
in its error; :func:`write_config` writes the resolved config (a tiny TOML writer that
:mod:`tomllib` reads back).
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mergeirl.errors import InputError
from mergeirl.io import write_text

# The thesis's defaults.  The type of each default is the type a user's value must have
# (an int is accepted where a float is expected).
DEFAULTS: dict[str, Any] = {
    "extract": {
        "lane": 6,
        "location": "i-80",
        "statespace": "thesis",
        "default_length": 14.0,
        "n_samples": 1000,
        "seed": 0,
        "gamma": 0.99,
    },
    "sections": {
        "method": "splitmerge",
        "atom": 2.5,
        "epsilon": 0.2,
        "delta": 0.32,
        "min_length_ft": 50.0,
        "min_support": "auto",
        "test_level": 0.05,
        "n_draws": 200,
        "into": "closest",
        "unseen": "drop",
        "max_rounds": 50,
        "max_sections": 8,
        "criterion": "heldout",
        "n_folds": 5,
        "alpha": 0.5,
        "bin_ft": 10.0,
        "seed": 0,
    },
    "infer": {
        "method": "mcmc",
        "seed": 0,
        "lw": {
            "samples": 500_000,
            "proposal": "prior",
            "divide": True,
            "workers": "auto",
            "scheduler": "",
        },
        "mcmc": {
            "chart": "rewards",
            "chains": 2,
            "max_tree_depth": 5,
            "warmup": 150,
            "draws": 100,
            "divide": False,
            "workers": "auto",
            "scheduler": "",
        },
    },
    "evaluate": {
        "fraction": 0.2,
        "seed": 0,
        "truth": "",
    },
    "report": {
        "dpi": 110,
    },
}

METHODS = ("mcmc", "lw")

AUTO = "auto"
# Keys that take "auto" (-> None) or a value of this type.
AUTO_OR = {"min_support": int, "workers": int}
# String keys whose empty value means "not set" (-> None).
EMPTY_IS_NONE = {"scheduler", "truth"}


def defaults() -> dict[str, Any]:
    """A fresh copy of the thesis's defaults."""
    return copy.deepcopy(DEFAULTS)


def _typename(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    return type(value).__name__


def _check_value(where: str, default: Any, value: Any) -> Any:
    """``value`` if it has the type of ``default`` (ints widen to floats), else InputError."""
    key = where.rsplit(".", 1)[-1]
    if key in AUTO_OR:
        if value == AUTO or (isinstance(value, AUTO_OR[key]) and not isinstance(value, bool)):
            return value
        raise InputError(f"{where}: must be \"auto\" or {_typename(AUTO_OR[key]())}, got {value!r}")
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            value = float(value)
            ok = math.isfinite(value)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:  # pragma: no cover - the schema holds only the types above
        ok = False
    if not ok:
        raise InputError(f"{where}: must be {_typename(default)}, got {value!r}")
    return value


def _merge(where: str, base: dict[str, Any], update: Mapping[str, Any]) -> None:
    """Merge ``update`` into ``base`` in place, checking keys and types against ``base``."""
    for key, value in update.items():
        name = f"{where}.{key}" if where else str(key)
        if key not in base:
            known = ", ".join(sorted(base))
            raise InputError(f"{name}: unknown key (known: {known})")
        if isinstance(base[key], dict):
            if not isinstance(value, Mapping):
                raise InputError(f"{name}: must be a table")
            _merge(name, base[key], value)
        else:
            if isinstance(value, Mapping):
                raise InputError(f"{name}: must be {_typename(base[key])}, not a table")
            base[key] = _check_value(name, base[key], value)


def _validate(cfg: dict[str, Any]) -> None:
    """Checks of values (not just types) that the stages would otherwise fail on late."""
    ex, sec, inf, ev = cfg["extract"], cfg["sections"], cfg["infer"], cfg["evaluate"]
    if inf["method"] not in METHODS:
        raise InputError(f"infer.method: must be one of {', '.join(METHODS)}, got {inf['method']!r}")
    if not 0.0 < ev["fraction"] < 1.0:
        raise InputError(f"evaluate.fraction: must be between 0 and 1, got {ev['fraction']}")
    if not 0.0 < ex["gamma"] < 1.0:
        raise InputError(f"extract.gamma: must be between 0 and 1, got {ex['gamma']}")
    for name, val in (("extract.n_samples", ex["n_samples"]), ("infer.lw.samples", inf["lw"]["samples"]),
                      ("infer.mcmc.chains", inf["mcmc"]["chains"]), ("infer.mcmc.draws", inf["mcmc"]["draws"]),
                      ("infer.mcmc.max_tree_depth", inf["mcmc"]["max_tree_depth"]),
                      ("report.dpi", cfg["report"]["dpi"])):
        if val < 1:
            raise InputError(f"{name}: must be at least 1, got {val}")
    from mergeirl.inference.mcmc import MAX_TREE_DEPTH

    if inf["mcmc"]["max_tree_depth"] > MAX_TREE_DEPTH:
        raise InputError(f"infer.mcmc.max_tree_depth: must be at most {MAX_TREE_DEPTH}, "
                         f"got {inf['mcmc']['max_tree_depth']}")
    if inf["mcmc"]["warmup"] < 0:
        raise InputError(f"infer.mcmc.warmup: must be at least 0, got {inf['mcmc']['warmup']}")
    for name, val in (("sections.atom", sec["atom"]), ("sections.epsilon", sec["epsilon"]),
                      ("sections.delta", sec["delta"])):
        if val <= 0:
            raise InputError(f"{name}: must be positive, got {val}")
    for name, val, choices in _choices(cfg):
        if val not in choices:
            raise InputError(f"{name}: must be one of {', '.join(choices)}, got {val!r}")


def _choices(cfg: dict[str, Any]) -> list[tuple[str, Any, tuple[str, ...]]]:
    """(key, value, allowed values) of the keys that name a choice, from the stages' own lists."""
    from mergeirl import sections
    from mergeirl.inference.mcmc import CHARTS
    from mergeirl.inference.proposals import PROPOSALS

    sec = cfg["sections"]
    return [("sections.method", sec["method"], tuple(sections.METHODS)),
            ("sections.criterion", sec["criterion"], tuple(sections.CRITERIA)),
            ("sections.unseen", sec["unseen"], tuple(sections.UNSEEN_RULES)),
            ("sections.into", sec["into"], ("closest", "previous")),
            ("infer.lw.proposal", cfg["infer"]["lw"]["proposal"], tuple(PROPOSALS)),
            ("infer.mcmc.chart", cfg["infer"]["mcmc"]["chart"], tuple(CHARTS))]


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


def load_config(path: Path | str | None = None, overrides: Mapping[str, Any] | None = None
                ) -> dict[str, Any]:
    """The resolved configuration: defaults, then the TOML file at ``path``, then ``overrides``.

    ``overrides`` maps dotted keys (``"infer.method"``) or tables to values; ``None`` values
    are ignored (an option the user did not give).  Unknown keys, wrong types and
    out-of-range values raise :class:`InputError` naming the key.
    """
    cfg = defaults()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: config file not found")
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: not valid TOML ({exc})") from None
        try:
            _merge("", cfg, data)
            _validate(cfg)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
    if overrides:
        _merge("", cfg, _dotted({k: v for k, v in overrides.items() if v is not None}))
    _validate(cfg)
    return cfg


def set_seed(cfg: dict[str, Any], seed: int) -> dict[str, Any]:
    """Set every stage's seed to ``seed`` (the ``--seed`` of ``run`` and ``demo``), in place."""
    for table in ("extract", "sections", "infer", "evaluate"):
        cfg[table]["seed"] = int(seed)
    return cfg


def _unset(key: str, value: Any) -> Any:
    if (key in AUTO_OR and value == AUTO) or (key in EMPTY_IS_NONE and value == ""):
        return None
    return value


def stage_options(cfg: dict[str, Any], table: str) -> dict[str, Any]:
    """Keyword options for a stage from one table: unset values become None, sub-tables dropped."""
    return {k: _unset(k, v) for k, v in cfg[table].items() if not isinstance(v, dict)}


def infer_options(cfg: dict[str, Any], method: str | None = None) -> tuple[str, dict[str, Any]]:
    """(method, options) for :func:`mergeirl.inference.fit` / ``infer_run`` from ``[infer]``."""
    method = method or cfg["infer"]["method"]
    if method not in METHODS:
        raise InputError(f"infer.method: must be one of {', '.join(METHODS)}, got {method!r}")
    opts = {"seed": cfg["infer"]["seed"]}
    opts.update({k: _unset(k, v) for k, v in cfg["infer"][method].items()})
    return method, opts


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
    """Write the resolved config as TOML (atomically), with a header naming the package version."""
    from mergeirl import __version__

    header = f"# mergeirl {__version__}: the resolved configuration of this run\n\n"
    return write_text(path, header + to_toml(cfg))
