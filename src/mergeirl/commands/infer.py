"""``mergeirl infer RUN``: posterior rewards and policies per task (thesis Ch. 4).

A thin layer over :func:`mergeirl.inference.infer_run`: the flags are those of the option
records in :mod:`mergeirl.inference.options` (one per method), and a flag that does not
belong to the chosen method is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from typing import Any

from mergeirl.errors import InputError

HELP = "infer each task's reward and policy; write posterior.npz and summary.json"


def _records() -> dict[str, Any]:
    """The option record of each (model, method) table, from :class:`InferOptions` itself."""
    from mergeirl.inference.options import InferOptions

    return dict(InferOptions.nested())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.inference.options import InferOptions
    from mergeirl.options import add_union_arguments

    parser.add_argument("run", metavar="RUN", help="run folder (trajectories, MDP, sections)")
    InferOptions.add_arguments(parser)
    add_union_arguments(parser, _records())
    parser.add_argument("--restart", action="store_true",
                        help="lw: discard a checkpoint instead of resuming from it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def options_from_args(args: argparse.Namespace, base: Any = None) -> Any:
    """The :class:`~mergeirl.inference.options.InferOptions` of parsed flags over ``base``;
    errors name the flag, and a flag of another method is refused."""
    from mergeirl.inference.options import InferOptions

    opts = InferOptions.from_args(args, base=base)
    given: dict[str, Any] = {}
    for table, cls in _records().items():
        for name, value in cls.given(args).items():
            given.setdefault(name, (value, set()))[1].add(table)
    record = opts.method_options()
    values = {}
    for name, (value, tables) in given.items():
        if opts.table not in tables:
            flag = _records()[next(iter(tables))].flag_of(name)
            raise InputError(f"{flag}: not an option of --model {opts.model} --method "
                             f"{opts.method} (it is one of {', '.join(sorted(tables))})")
        values[name] = value
    sub = type(record).make(values, base=record, label=type(record).flag_of)
    return dataclasses.replace(opts, **{opts.table: sub})  # type: ignore[arg-type]


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """A short human summary of a summary.json."""
    lines = [f"model {summary.get('model')}, method {summary.get('method')}, "
             f"{summary.get('samples')} samples, seed {summary.get('seed')}"]
    lines.append(f"  effective sample size {_fmt(summary.get('ess'), '.2f')}, "
                 f"largest weight {_fmt(summary.get('max_weight'), '.3g')}, "
                 f"log evidence {_fmt(summary.get('log_evidence'), '.2f')}")
    lines.append(f"  {_fmt(summary.get('seconds'), '.1f')} s "
                 f"({_fmt(summary.get('samples_per_second'), ',.0f')} samples/s)")
    if summary.get("c_mean") is not None:
        lines.append("  mean c per task: " + ", ".join(f"{c:.3g}" for c in summary["c_mean"]))
    return lines


def main(args: argparse.Namespace) -> int:
    from mergeirl.inference import infer_run
    from mergeirl.inference.lw import LowESSWarning, sigterm_as_interrupt

    # The low-ESS warning is printed below as one clean line; the warnings module's copy
    # would repeat it with a source location.
    warnings.simplefilter("ignore", LowESSWarning)
    opts = options_from_args(args)
    with sigterm_as_interrupt():
        summary = infer_run(args.run, opts, progress=not args.no_progress,
                            restart=args.restart)
    if summary.get("warning"):
        sys.stderr.write(f"warning: {summary['warning']}\n")
    for line in summary_lines(summary):
        print(line)
    print(summary["posterior"])
    return 0
