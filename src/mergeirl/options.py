"""Stage options: one frozen record per stage, the single source of its defaults.

Each stage declares its options once, as a frozen dataclass whose fields are made with
:func:`option` (default, help text, allowed values or range, command-line flag).  From
that one declaration come

* the TOML table of the run configuration (:meth:`Options.to_table`,
  :meth:`Options.from_table`; ``"auto"`` / ``""`` stand for None, since TOML has no null),
* the command line's flags (:meth:`Options.add_arguments`, :meth:`Options.from_args`;
  every flag defaults to "not given", so the record's default holds),
* the validation (``__post_init__``), so a configuration that validates also runs.

Errors are :class:`~mergeirl.errors.InputError` naming the option as the user wrote it:
``sections.epsilon`` from a config file, ``--epsilon`` from the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, TypeVar

from mergeirl.errors import InputError

OptionsT = TypeVar("OptionsT", bound="Options")

AUTO = "auto"  # TOML spelling of None for numbers
EMPTY = ""  # TOML spelling of None for strings


class OptionError(InputError):
    """A bad option value (an :class:`~mergeirl.errors.InputError`); :meth:`Options.make`
    re-raises it naming the option as the user wrote it (``table.key`` or ``--flag``)."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"{name}: {message}")
        self.name = name
        self.message = message


def option(default: Any, *, help: str, choices: Sequence[Any] | None = None,
           ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None, flag: str | None = None, cli: bool = True,
           metavar: str | None = None) -> Any:
    """A dataclass field of an :class:`Options` record.

    ``choices``: the allowed values; ``ge``/``gt``/``le``/``lt``: bounds of a number;
    ``flag``: the command-line flag (default ``--name-with-dashes``); ``cli=False``: the
    option exists in the config and the Python API only.
    """
    meta = {"help": help, "choices": tuple(choices) if choices is not None else None,
            "ge": ge, "gt": gt, "le": le, "lt": lt, "flag": flag, "cli": cli,
            "metavar": metavar}
    return dataclasses.field(default=default, metadata=meta)


def _typename(tp: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _describe(value: Any) -> str:
    return repr(value)


class Options:
    """Mixin of the frozen per-stage option records (see the module docstring)."""

    # the TOML table / config prefix of the record (e.g. "sections", "infer.mcmc")
    TABLE: ClassVar[str] = ""

    # -- introspection -------------------------------------------------------------------
    @classmethod
    def _hints(cls) -> dict[str, Any]:
        return typing.get_type_hints(cls)

    @classmethod
    def _fields(cls) -> list[dataclasses.Field]:  # type: ignore[type-arg]
        return list(dataclasses.fields(cls))  # type: ignore[arg-type]

    @classmethod
    def _spec(cls, name: str) -> tuple[Any, bool]:
        """(scalar type, None allowed) of a field, or (an Options subclass, False)."""
        tp = cls._hints()[name]
        args = typing.get_args(tp)
        nullable = type(None) in args
        if args:
            rest = [a for a in args if a is not type(None)]
            tp = rest[0] if len(rest) == 1 else tp
        return tp, nullable

    @classmethod
    def nested(cls) -> dict[str, type[Options]]:
        """The fields that are option records of their own (TOML sub-tables)."""
        out = {}
        for f in cls._fields():
            tp, _ = cls._spec(f.name)
            if isinstance(tp, type) and issubclass(tp, Options):
                out[f.name] = tp
        return out

    # -- validation ----------------------------------------------------------------------
    def __post_init__(self) -> None:
        for f in self._fields():
            tp, nullable = self._spec(f.name)
            value = getattr(self, f.name)
            if isinstance(tp, type) and issubclass(tp, Options):
                if not isinstance(value, tp):
                    raise OptionError(f.name, f"must be {tp.__name__}, got {_describe(value)}")
                continue
            checked = _check(f, tp, nullable, value)
            if checked is not value:
                object.__setattr__(self, f.name, checked)
        self.check()

    def check(self) -> None:
        """Checks across fields; raise :class:`OptionError` (override in a record)."""

    # -- construction with errors named as the user wrote them ---------------------------
    @classmethod
    def make(cls: type[OptionsT], values: Mapping[str, Any], *,
             label: Callable[[str], str] | None = None, base: OptionsT | None = None) -> OptionsT:
        """The record with ``values`` replacing the defaults (or ``base``'s); an unknown key
        or a bad value raises InputError naming it through ``label(name)``."""
        label = label or (lambda name: f"{cls.TABLE}.{name}" if cls.TABLE else name)
        known = {f.name for f in cls._fields()}
        for key in values:
            if key not in known:
                raise InputError(f"{label(key)}: unknown option (known: {', '.join(sorted(known))})")
        try:
            return (dataclasses.replace(base, **values) if base is not None  # type: ignore[type-var]
                    else cls(**values))
        except OptionError as exc:
            raise InputError(f"{label(exc.name)}: {exc.message}") from None

    # -- TOML ----------------------------------------------------------------------------
    @classmethod
    def from_table(cls: type[OptionsT], table: Mapping[str, Any], where: str | None = None,
                   base: OptionsT | None = None) -> OptionsT:
        """The record from a TOML table (``"auto"``/``""`` -> None); errors name ``where.key``."""
        where = cls.TABLE if where is None else where
        label = (lambda name: f"{where}.{name}") if where else (lambda name: name)
        if not isinstance(table, Mapping):
            raise InputError(f"{where or 'config'}: must be a table")
        nested = cls.nested()
        values: dict[str, Any] = {}
        for key, value in table.items():
            if key in nested:
                if not isinstance(value, Mapping):
                    raise InputError(f"{label(key)}: must be a table")
                sub_base = getattr(base, key) if base is not None else None
                values[key] = nested[key].from_table(value, label(key), sub_base)
                continue
            if isinstance(value, Mapping):
                if key in {f.name for f in cls._fields()}:
                    raise InputError(f"{label(key)}: must be a value, not a table")
            if key in {f.name for f in cls._fields()} and cls._spec(key)[1]:
                value = _from_toml(value)
            values[key] = value
        return cls.make(values, label=label, base=base)

    def to_table(self) -> dict[str, Any]:
        """The TOML table of this record (None -> ``"auto"`` or ``""``)."""
        out: dict[str, Any] = {}
        for f in self._fields():
            value = getattr(self, f.name)
            if isinstance(value, Options):
                out[f.name] = value.to_table()
            elif value is None:
                tp, _ = self._spec(f.name)
                out[f.name] = EMPTY if tp is str else AUTO
            elif isinstance(value, tuple):
                out[f.name] = list(value)
            else:
                out[f.name] = value
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain values (None stays None), nested records as dicts: for JSON and kwargs."""
        return {f.name: (getattr(self, f.name).to_dict()
                         if isinstance(getattr(self, f.name), Options) else getattr(self, f.name))
                for f in self._fields()}

    # -- command line --------------------------------------------------------------------
    @classmethod
    def flag_of(cls, name: str) -> str:
        f = next(f for f in cls._fields() if f.name == name)
        return f.metadata.get("flag") or "--" + name.replace("_", "-")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser | Any, *,
                      only: Sequence[str] | None = None, exclude: Sequence[str] = (),
                      prefix: str = "") -> None:
        """Add a flag per option (default: not given, so the record's default holds).

        ``prefix`` is put before each help text (e.g. ``"lw: "``).  Booleans whose default
        is False become ``--flag``; those whose default is True become ``--no-flag``.
        """
        for f in cls._fields():
            if (only is not None and f.name not in only) or f.name in exclude:
                continue
            if not f.metadata.get("cli", True):
                continue
            tp, nullable = cls._spec(f.name)
            if isinstance(tp, type) and issubclass(tp, Options):
                continue
            flag = cls.flag_of(f.name)
            default = f.default
            if tp is bool:
                if default:
                    neg = flag if flag.startswith("--no-") else "--no-" + flag[2:]
                    parser.add_argument(neg, dest=f.name, action="store_const", const=False,
                                        default=None, help=_switch_help(prefix, f, True))
                else:
                    parser.add_argument(flag, dest=f.name, action="store_const", const=True,
                                        default=None, help=_switch_help(prefix, f, False))
                continue
            help_text = f"{prefix}{f.metadata['help']} (default {_shown(default)})"
            _value_flag(parser, flag, f, tp, help_text)

    @classmethod
    def given(cls, args: argparse.Namespace) -> dict[str, Any]:
        """The options the user gave on the command line (those not None in ``args``)."""
        return {f.name: getattr(args, f.name) for f in cls._fields()
                if getattr(args, f.name, None) is not None}

    @classmethod
    def from_args(cls: type[OptionsT], args: argparse.Namespace, base: OptionsT | None = None) -> OptionsT:
        """The record from parsed flags over ``base`` (default: the defaults); errors name
        the flag."""
        return cls.make(cls.given(args), label=cls.flag_of, base=base)


def _check(f: dataclasses.Field, tp: Any, nullable: bool, value: Any) -> Any:  # type: ignore[type-arg]
    """``value`` checked against the field's type and metadata (ints widen to floats)."""
    name = f.name
    if value is None:
        if nullable:
            return None
        raise OptionError(name, f"must be {_typename(tp)}, got None")
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            value = float(value)
            ok = math.isfinite(value)
    elif tp is str:
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        what = _typename(tp) + (f" or {AUTO!r}" if nullable and tp is not str else "")
        raise OptionError(name, f"must be {what}, got {_describe(value)}")
    meta = f.metadata
    choices = meta.get("choices")
    if choices and value not in choices:
        raise OptionError(name, f"must be one of {', '.join(map(str, choices))}, got {value!r}")
    for key, test, word in (("ge", lambda v, b: v >= b, "at least"),
                            ("gt", lambda v, b: v > b, "greater than"),
                            ("le", lambda v, b: v <= b, "at most"),
                            ("lt", lambda v, b: v < b, "less than")):
        bound = meta.get(key)
        if bound is not None and not test(value, bound):
            raise OptionError(name, f"must be {word} {bound:g}, got {value:g}")
    return value


def _from_toml(value: Any) -> Any:
    return None if isinstance(value, str) and value in (AUTO, EMPTY) else value


def _parser_for(flag: str, tp: Any) -> Callable[[str], Any]:
    """An argparse ``type`` that names the flag in its one-line error."""
    if tp is str:
        return str

    def parse(text: str) -> Any:
        try:
            return tp(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {_typename(tp)}, got {text!r}") from None

    return parse


def _shown(default: Any) -> str:
    """A default as a flag's help shows it."""
    if default is None:
        return "unset"
    return "none" if default == "" else str(default)


def _switch_help(prefix: str, f: dataclasses.Field, on: bool,  # type: ignore[type-arg]
                 text: str | None = None) -> str:
    """The help of a boolean option's one flag: ``--no-X`` turns off what is on by default,
    ``--X`` turns on what is off."""
    what = f.metadata["help"] if text is None else text
    return f"{prefix}{what} (on by default; this flag turns it off)" if on else \
        f"{prefix}{what} (off by default; this flag turns it on)"


def add_union_arguments(parser: argparse.ArgumentParser | Any,
                        records: Mapping[str, type[Options]]) -> dict[str, set[str]]:
    """Flags for the options of several records at once (e.g. one per method), each flag
    once, its help saying which records use it; returns ``{field: labels using it}``.

    A boolean whose default differs between records gets both ``--flag`` and ``--no-flag``.
    """
    users: dict[str, set[str]] = {}
    fields: dict[str, tuple[type[Options], dataclasses.Field]] = {}  # type: ignore[type-arg]
    defaults: dict[str, set[Any]] = {}
    for label, cls in records.items():
        for f in cls._fields():
            if not f.metadata.get("cli", True) or f.name in cls.nested():
                continue
            users.setdefault(f.name, set()).add(label)
            fields.setdefault(f.name, (cls, f))
            defaults.setdefault(f.name, set()).add(f.default)
    for name, (cls, f) in fields.items():
        tp, _ = cls._spec(name)
        labels = [lb for lb in records if lb in users[name]]
        prefix = "" if len(labels) == len(records) else ", ".join(labels) + ": "
        values = {lb: getattr(records[lb](), name) for lb in labels}
        values = {lb: _shown(v) for lb, v in values.items()}
        shown = (str(next(iter(values.values()))) if len(set(map(str, values.values()))) == 1
                 else ", ".join(f"{lb} {v}" for lb, v in values.items()))
        what = f.metadata["help"]
        for lb in labels:  # a record's own prefix ("lw: ...") is replaced by the union's
            if what.startswith(f"{lb}: "):
                what = what[len(lb) + 2:]
        help_text = f"{prefix}{what} (default {shown})"
        flag = cls.flag_of(name)
        if tp is bool and len(defaults[name]) == 1:  # one flag, as in Options.add_arguments
            on = True in defaults[name]
            parser.add_argument("--no-" + flag[2:] if on else flag, dest=name,
                                action="store_const", const=not on, default=None,
                                help=_switch_help(prefix, f, on, what))
            continue
        if tp is bool:
            group = parser.add_mutually_exclusive_group()
            if False in defaults[name]:
                group.add_argument(flag, dest=name, action="store_const", const=True,
                                   default=None, help=help_text)
            if True in defaults[name]:
                group.add_argument("--no-" + flag[2:], dest=name, action="store_const",
                                   const=False, default=None,
                                   help=help_text if False not in defaults[name]
                                   else f"the opposite of {flag}")
            continue
        _value_flag(parser, flag, f, tp, help_text)
    return users


def _value_flag(parser: argparse.ArgumentParser | Any, flag: str, f: dataclasses.Field,  # type: ignore[type-arg]
                tp: Any, help_text: str) -> None:
    """``flag VALUE`` for a field (default: not given)."""
    kw: dict[str, Any] = {"dest": f.name, "default": None, "help": help_text,
                          "type": _parser_for(flag, tp)}
    if f.metadata.get("choices"):
        kw["choices"] = f.metadata["choices"]
    if f.metadata.get("metavar"):
        kw["metavar"] = f.metadata["metavar"]
    parser.add_argument(flag, **kw)
