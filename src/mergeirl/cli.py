"""The ``mergeirl`` command: a thin layer over the Python API.

Each sub-command lives in ``mergeirl.commands.<name>`` and exposes ``HELP`` (one line),
``add_arguments(parser)`` and ``main(args) -> int``.  User errors (:class:`InputError`,
bad arguments) print one line ``mergeirl <cmd>: error: ...`` and exit with code 2; any
other exception (a bug) prints one line ``mergeirl <cmd>: internal error: ...`` and exits
with code 1 (``MERGEIRL_DEBUG=1`` shows its traceback instead).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import sys
from collections.abc import Sequence

from mergeirl import __version__
from mergeirl.errors import InputError

COMMANDS = ("simulate", "extract", "sections", "infer", "evaluate", "predict", "report", "run",
            "demo")


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block) and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _load(name: str):  # type: ignore[no-untyped-def]
    try:
        return importlib.import_module(f"mergeirl.commands.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"mergeirl.commands.{name}":
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mergeirl", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"mergeirl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        mod = _load(name)
        if mod is None:
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_main=mod.main)
    return parser


@functools.lru_cache(maxsize=1)
def _parser() -> argparse.ArgumentParser:
    # building every command's flags from the option records takes about a second: once
    # per process (parsing does not change a parser)
    return build_parser()


def main(argv: Sequence[str] | None = None) -> int:
    prog = "mergeirl"
    try:
        parser = _parser()
        args = parser.parse_args(argv)
        if not getattr(args, "_main", None):
            parser.print_help()
            return 2
        prog = f"mergeirl {args.command}"
        # the command's main looked up now, not when the parser was built
        run = getattr(_load(args.command), "main", args._main)
        return int(run(args) or 0)
    except InputError as exc:
        msg = " ".join(str(exc).split())
        sys.stderr.write(f"{prog}: error: {msg}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted (work done so far is kept where the stage supports resuming)\n")
        return 130
    except Exception as exc:  # a bug, not bad input: still one line, unless asked for more
        if os.environ.get("MERGEIRL_DEBUG"):
            raise
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        sys.stderr.write(f"{prog}: internal error: {msg} (set MERGEIRL_DEBUG=1 for the "
                         f"traceback)\n")
        return 1

if __name__ == "__main__":
    raise SystemExit(main())
