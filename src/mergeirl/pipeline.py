"""From files to findings in one call: extract, sections, infer, evaluate and report.

:func:`run_pipeline` runs the stages in order on one run folder with one resolved
configuration (:mod:`mergeirl.config`, every default the thesis's) and writes that
configuration into the folder as ``config.toml``.  :func:`demo` first simulates the
default synthetic traffic (three sections with known rewards, :mod:`mergeirl.simulate`)
into ``RUN/data`` and then runs the pipeline on it, with the simulator's truth given to
the evaluation.  Each stage prints one line with its timing (to stderr) beside its own
progress bars.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mergeirl.config import (
    METHODS,
    infer_options,
    load_config,
    stage_options,
    stage_record,
    write_config,
)
from mergeirl.errors import InputError
from mergeirl.runfolder import CONFIG_TOML

DEFAULT_DEMO_RUN = Path("runs") / "demo"
STAGES = ("extract", "sections", "infer", "evaluate", "report")


def _line(progress: bool, text: str) -> None:
    if progress:
        sys.stderr.write(text + "\n")
        sys.stderr.flush()


def _stage(k: int, name: str, progress: bool, work: Callable[[], Any],
           describe: Callable[[Any], str] | None = None) -> Any:
    """Run one stage between a start line and a done line with its wall time."""
    _line(progress, f"[{k}/{len(STAGES)}] {name} ...")
    t0 = time.perf_counter()
    out = work()
    extra = f": {describe(out)}" if describe is not None else ""
    _line(progress, f"[{k}/{len(STAGES)}] {name} done in {time.perf_counter() - t0:.1f} s{extra}")
    return out


def run_pipeline(inputs: Sequence[Path | str], run: Path | str, config: dict[str, Any] | None = None,
                 *, progress: bool = True) -> dict[str, Any]:
    """Run every stage on NGSIM ``inputs`` into the run folder ``run``.

    ``config`` is a resolved configuration (:func:`mergeirl.config.load_config`; default:
    the thesis's).  Returns ``{"run", "config", "extract", "sections", "infer", "evaluate",
    "report", "seconds"}``: each stage's summary and the report's path.
    """
    cfg = config if config is not None else load_config()
    paths = [Path(p) for p in inputs]
    if not paths:
        raise InputError("run: give at least one input file")
    for p in paths:
        if not p.is_file():
            raise InputError(f"{p}: file not found")
    run = Path(run)
    if run.exists() and not run.is_dir():
        raise InputError(f"{run}: exists and is not a folder")
    method, fit_opts = infer_options(cfg)
    ev = stage_options(cfg, "evaluate")
    truth = ev.pop("truth")
    if truth is not None and not Path(truth).is_file():
        raise InputError(f"evaluate.truth: {truth}: file not found")
    from mergeirl.evaluate import evaluate_run
    from mergeirl.extract import extract_run
    from mergeirl.inference import infer_run
    from mergeirl.report import report_run
    from mergeirl.sections import sections_run

    run.mkdir(parents=True, exist_ok=True)
    write_config(run / CONFIG_TOML, cfg)
    t0 = time.perf_counter()
    out: dict[str, Any] = {"run": run, "config": cfg}
    out["extract"] = _stage(1, "extract", progress,
                            lambda: extract_run(paths, run, **stage_options(cfg, "extract"),
                                                progress=progress),
                            lambda s: f"{s['vehicles']} vehicles, {s['frames']} car-A frames")
    out["sections"] = _stage(2, "sections", progress,
                             lambda: sections_run(run, **stage_options(cfg, "sections"),
                                                  progress=progress),
                             lambda s: "bounds " + ", ".join(f"{lo:g}-{hi:g}" for lo, hi in s["bounds"]))
    out["infer"] = _stage(3, f"infer ({fit_opts['model']}, {method})", progress,
                          lambda: infer_run(run, stage_record(cfg, "infer"),  # type: ignore[arg-type]
                                            progress=progress))
    if isinstance(out["infer"], dict) and out["infer"].get("warning"):
        # the same one line as `mergeirl infer` (not converged, or a degenerate weighting)
        sys.stderr.write(f"warning: {out['infer']['warning']}\n")
    refit = {k: v for k, v in fit_opts.items() if k != "seed"}
    out["evaluate"] = _stage(4, "evaluate", progress,
                             lambda: evaluate_run(run, truth=truth, fraction=ev["fraction"],
                                                  seed=ev["seed"], method=method,
                                                  fit_seed=fit_opts["seed"], progress=progress,
                                                  **refit),
                             _describe_evaluation)
    out["report"] = _stage(5, "report", progress,
                           lambda: report_run(run, **stage_options(cfg, "report"), progress=False),
                           str)
    out["seconds"] = time.perf_counter() - t0
    _line(progress, f"done in {out['seconds']:.1f} s: {out['report']}")
    return out


def _describe_evaluation(e: dict[str, Any]) -> str:
    h = e["heldout"]
    text = ", ".join(f"{k} {v:.4f}" for k, v in h.items() if k in ("model", "pooled", "empirical",
                                                                    "uniform", "truth"))
    return f"held-out log-lik per step: {text}"


def demo(run: Path | str | None = None, *, seed: int | None = None, method: str | None = None,
         n_vehicles: int | None = None, config: dict[str, Any] | None = None,
         progress: bool = True) -> Path:
    """Simulate the default data into ``run/data`` and run the whole pipeline; return the
    report's path.  ``run`` defaults to ``runs/demo``; ``seed`` (default 0) seeds the simulation
    and, when given, every stage (else the config's seeds hold); ``method`` overrides the
    inference method (default: the config's, mcmc)."""
    from mergeirl.config import set_seed
    from mergeirl.simulate import simulate_to_dir

    run = Path(run) if run is not None else DEFAULT_DEMO_RUN
    if run.exists() and not run.is_dir():
        raise InputError(f"{run}: exists and is not a folder")
    cfg = config if config is not None else load_config()
    if seed is not None:
        set_seed(cfg, seed)
    if method is not None:
        if method not in METHODS:
            raise InputError(f"method: must be one of {', '.join(METHODS)}, got {method!r}")
        cfg["infer"]["method"] = method
    sim_kw: dict[str, Any] = {"seed": 0 if seed is None else seed, "progress": progress}
    if n_vehicles is not None:
        sim_kw["n_vehicles"] = n_vehicles
    t0 = time.perf_counter()
    _line(progress, f"[0/{len(STAGES)}] simulate ...")
    paths = simulate_to_dir(run / "data", **sim_kw)
    _line(progress, f"[0/{len(STAGES)}] simulate done in {time.perf_counter() - t0:.1f} s: "
                    f"{paths['trajectories']}")
    cfg["evaluate"]["truth"] = str(paths["truth"])
    out = run_pipeline([paths["trajectories"]], run, cfg, progress=progress)
    return Path(out["report"])

