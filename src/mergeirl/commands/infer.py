"""``mergeirl infer RUN``: posterior rewards and policies per task (thesis Ch. 4).

``--method lw`` is the thesis's likelihood weighting (Figs 4.4-4.6), streamed and
checkpointed (:func:`mergeirl.inference.lw.lw_run`); ``--method mcmc`` NUTS over log-Gamma
rewards (``--chart rewards``, :mod:`mergeirl.inference.logreward`) or policy logits
(``--chart logits``, :mod:`mergeirl.inference.mcmc`); accurate posterior means, but the chains
do not yet converge by R-hat (see the README), the default when it is installed.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import warnings
from typing import Any

HELP = "infer each task's reward and policy; write posterior.npz and summary.json"


def default_method() -> str:
    """``mcmc`` when :mod:`mergeirl.inference.mcmc` exists, else ``lw``."""
    return "mcmc" if importlib.util.find_spec("mergeirl.inference.mcmc") is not None else "lw"


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mergeirl.inference.mcmc import CHARTS

    parser.add_argument("run", metavar="RUN", help="run folder (trajectories, MDP, sections)")
    parser.add_argument("--method", choices=("lw", "mcmc"), default=None,
                        help=f"inference method (default: {default_method()})")
    parser.add_argument("--samples", type=_positive, default=500_000, metavar="K",
                        help="lw: number of samples (default 500000, the thesis's)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--proposal", choices=("prior", "data"), default="prior",
                        help="lw: sample from the prior (the thesis) or from a data-informed "
                             "proposal (Ch. 5 'implicit sampling')")
    div = parser.add_mutually_exclusive_group()
    div.add_argument("--divide", dest="divide", action="store_true", default=None,
                     help="divide each task's log-likelihood by its number of trajectories "
                          "(the thesis's; default for lw)")
    div.add_argument("--no-divide", dest="divide", action="store_false",
                     help="use the full likelihood (default for mcmc)")
    parser.add_argument("--c-free", action="store_true",
                        help="lw: the c-free policy of Eq 5.2 instead of softmax(c Q)")
    parser.add_argument("--eta-alpha", type=float, default=None, metavar="RATE",
                        help="lw: rate of the reward hyperprior Exp (default 10, Sec 4.2.4)")
    parser.add_argument("--eta-beta", type=float, default=None, metavar="RATE",
                        help="lw: rate of the softmax hyperprior Exp (default 5, Sec 4.2.2)")
    parser.add_argument("--block-size", type=_positive, default=None, metavar="B",
                        help="lw: samples per block (a property of the run; default 1024)")
    parser.add_argument("--workers", type=_positive, default=None, metavar="N",
                        help="run on a local Dask cluster of N worker processes")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run on the Dask cluster at ADDRESS (e.g. tcp://host:8786)")
    parser.add_argument("--threads", type=_positive, default=None, metavar="N",
                        help="lw: threads in this process (default: all cores)")
    parser.add_argument("--checkpoint-every", type=float, default=None, metavar="SECONDS",
                        help="lw: seconds between checkpoints (default 10; 0: every block)")
    parser.add_argument("--restart", action="store_true",
                        help="lw: discard a checkpoint instead of resuming from it")
    parser.add_argument("--chains", type=_positive, default=None, help="mcmc: number of chains")
    parser.add_argument("--warmup", type=_positive, default=None, help="mcmc: warm-up steps")
    parser.add_argument("--draws", type=_positive, default=None, help="mcmc: draws per chain")
    parser.add_argument("--max-tree-depth", type=_positive, default=None, metavar="D",
                        help="mcmc: NUTS tree depth, up to 2^D - 1 leapfrog steps per draw "
                             "(default 5; deeper mixes better, README 'What mixes')")
    parser.add_argument("--chart", choices=CHARTS, default=None,
                        help="mcmc: NUTS over log-Gamma rewards (default) or policy logits")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """A short human summary of a summary.json."""
    lines = [f"method {summary.get('method')}, {summary.get('samples')} samples, "
             f"seed {summary.get('seed')}"]
    lines.append(f"  effective sample size {_fmt(summary.get('ess'), '.2f')}, "
                 f"largest weight {_fmt(summary.get('max_weight'), '.3g')}, "
                 f"log evidence {_fmt(summary.get('log_evidence'), '.2f')}")
    lines.append(f"  {_fmt(summary.get('seconds'), '.1f')} s "
                 f"({_fmt(summary.get('samples_per_second'), ',.0f')} samples/s)")
    if summary.get("c_mean") is not None:
        lines.append("  mean c per task: " + ", ".join(f"{c:.3g}" for c in summary["c_mean"]))
    return lines


def main(args: argparse.Namespace) -> int:
    from mergeirl.inference.lw import LowESSWarning, sigterm_as_interrupt

    # The low-ESS warning is printed below as one clean line; the warnings module's copy
    # would repeat it with a source location.
    warnings.simplefilter("ignore", LowESSWarning)
    method = args.method or default_method()
    common = {"seed": args.seed, "workers": args.workers, "scheduler": args.scheduler,
              "progress": not args.no_progress}
    with sigterm_as_interrupt():
        if method == "lw":
            from mergeirl.inference.lw import CHECKPOINT_EVERY, DEFAULT_BLOCK, lw_run

            summary = lw_run(args.run, samples=args.samples, proposal=args.proposal,
                             divide=True if args.divide is None else args.divide,
                             restart=args.restart, c_free=args.c_free,
                             block_size=args.block_size or DEFAULT_BLOCK, threads=args.threads,
                             checkpoint_every=(CHECKPOINT_EVERY if args.checkpoint_every is None
                                               else args.checkpoint_every),
                             eta_alpha=args.eta_alpha, eta_beta=args.eta_beta, **common)
        else:
            from mergeirl.inference.mcmc import mcmc_run

            extra = {k: getattr(args, k) for k in ("chains", "warmup", "draws", "chart", "max_tree_depth")
                     if getattr(args, k) is not None}
            if args.divide is not None:
                extra["divide"] = args.divide
            summary = mcmc_run(args.run, **common, **extra)
    if summary.get("warning"):
        sys.stderr.write(f"warning: {summary['warning']}\n")
    for line in summary_lines(summary):
        print(line)
    print(summary.get("posterior", f"{args.run}/posterior.npz"))
    return 0
