"""From files to findings in one call: extract, sections, infer, evaluate and report.

:func:`run_pipeline` runs the stages in order on one run folder with one resolved
configuration (:mod:`mergeirl.config`: the thesis's settings, the structured reward model)
and writes that configuration into the folder as ``config.toml``.  :func:`demo` first
simulates the default synthetic traffic (three sections with known rewards,
:mod:`mergeirl.simulate`) into ``RUN/data`` and then runs the pipeline on it, with the
simulator's truth given to the evaluation.  Each stage prints one line with its timing (to stderr) beside its own
progress bars.  As make would, a stage whose outputs are in the folder and whose recorded
inputs and settings are the current ones is skipped, and says so
(:func:`mergeirl.provenance.up_to_date`).
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable, Mapping, Sequence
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


def _calls(paths: list[Path], run: Path, cfg: dict[str, Any], progress: bool
           ) -> dict[str, tuple[tuple[Any, ...], dict[str, Any]]]:
    """The (args, kwargs) of each stage's run-folder function under the configuration."""
    method, fit_opts = infer_options(cfg)
    ev = stage_options(cfg, "evaluate")
    truth = ev.pop("truth")
    refit = {k: v for k, v in fit_opts.items() if k != "seed"}
    return {
        "extract": ((paths, run), {**stage_options(cfg, "extract"), "progress": progress}),
        "sections": ((run,), {**stage_options(cfg, "sections"), "progress": progress}),
        "infer": ((run, stage_record(cfg, "infer")), {"progress": progress}),
        # every [evaluate] key (the split, the models compared, folds, curve, ...) as given
        "evaluate": ((run,), {"truth": truth, **ev, "method": method,
                              "fit_seed": fit_opts["seed"], "progress": progress, **refit}),
        "report": ((run,), {**stage_options(cfg, "report"), "progress": False}),
    }


def _recorded(run: Path, name: str) -> Any:
    """What a skipped stage would have returned: its JSON (the report: its page's path)."""
    from mergeirl import provenance
    from mergeirl.io import read_json
    from mergeirl.runfolder import REPORT_HTML

    if name == "report":
        return run / REPORT_HTML
    return read_json(run / provenance.RECORD_FILE[name])


def run_pipeline(inputs: Sequence[Path | str], run: Path | str, config: dict[str, Any] | None = None,
                 *, progress: bool = True) -> dict[str, Any]:
    """Run every stage on NGSIM ``inputs`` into the run folder ``run``, as make would.

    ``config`` is a resolved configuration (:func:`mergeirl.config.load_config`; default:
    :func:`mergeirl.config.defaults`).  Every stage's options are validated before anything
    is written.  A stage whose outputs are in the folder unchanged and whose recorded inputs (content
    hashes) and settings are this call's is skipped (printed as such, see
    :func:`mergeirl.provenance.up_to_date`); the others run, in order, each atomically.
    Returns ``{"run", "config", "extract", "sections", "infer", "evaluate", "report",
    "seconds", "skipped"}``: each stage's summary, the report's path and the stages skipped.
    """
    from mergeirl import provenance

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
    calls = _calls(paths, run, cfg, progress)
    truth = calls["evaluate"][1]["truth"]
    if truth is not None and not Path(truth).is_file():
        raise InputError(f"evaluate.truth: {truth}: file not found")
    from mergeirl.evaluate import evaluate_run
    from mergeirl.extract import extract_run
    from mergeirl.inference import infer_run
    from mergeirl.report import report_run
    from mergeirl.sections import sections_run

    for name, (args, kwargs) in calls.items():
        provenance.SETTINGS[name](*args, **kwargs)  # every option checked before any write

    functions: dict[str, Callable[..., Any]] = {
        "extract": extract_run, "sections": sections_run, "infer": infer_run,
        "evaluate": evaluate_run, "report": report_run}
    titles = {"infer": f"infer ({fit_opts['model']}, {method})"}
    describe: dict[str, Callable[[Any], str]] = {
        "extract": lambda s: f"{s['vehicles']} vehicles, {s['frames']} car-A frames",
        "sections": lambda s: "bounds " + ", ".join(f"{lo:g}-{hi:g}" for lo, hi in s["bounds"]),
        "evaluate": _describe_evaluation, "report": str}

    run.mkdir(parents=True, exist_ok=True)
    write_config(run / CONFIG_TOML, cfg)
    t0 = time.perf_counter()
    out: dict[str, Any] = {"run": run, "config": cfg, "skipped": []}
    for k, name in enumerate(STAGES, start=1):
        args, kwargs = calls[name]
        title = titles.get(name, name)
        if provenance.up_to_date(run, name, *args, **kwargs):
            _line(progress, f"[{k}/{len(STAGES)}] {title}: up to date (inputs and settings "
                            f"unchanged), skipped")
            out[name] = _recorded(run, name)
            out["skipped"].append(name)
            continue
        out[name] = _stage(k, title, progress,
                           functools.partial(functions[name], *args, **kwargs),
                           describe.get(name))
        if name == "infer" and isinstance(out["infer"], dict) and out["infer"].get("warning"):
            # the same one line as `mergeirl infer` (not converged, or a degenerate weighting)
            sys.stderr.write(f"warning: {out['infer']['warning']}\n")
    out["seconds"] = time.perf_counter() - t0
    _line(progress, f"done in {out['seconds']:.1f} s: {out['report']}")
    return out


def _describe_evaluation(e: dict[str, Any]) -> str:
    h = e["heldout"]
    text = ", ".join(f"{k} {v:.4f}" for k, v in h.items() if k in ("model", "pooled", "empirical",
                                                                    "uniform", "truth"))
    return f"held-out log-lik per step: {text}"


#: what the demo changes in the default configuration, so that it runs within 5 minutes on
#: 2 cores: the thesis's model is fitted beside the structured one (the report compares
#: them; 100 warm-up iterations), and evaluate's refits and comparison models run 2 chains
#: x (100 warm-up + 150 draws) (posterior means and predictive intervals, not a convergence
#: check).  The main structured fit keeps its 4 x 1,000 draws: with 500 a chain the largest
#: R-hat of its ~1,900 monitored entries reaches 1.013 by chance (the demo must converge).
DEMO_SETTINGS: dict[str, dict[str, Any]] = {
    "infer": {"beside": "thesis", "mcmc": {"warmup": 100}},
    "evaluate": {"refit_chains": 2, "refit_warmup": 100, "refit_draws": 150},
}


def demo_config(path: Path | str | None = None,
                overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The demo's configuration: the defaults with :data:`DEMO_SETTINGS`, then the TOML file
    at ``path`` over them (a key the file sets wins; the rest keep the demo's values), then
    ``overrides`` (as :func:`mergeirl.config.load_config`)."""
    return load_config(path, overrides, base=DEMO_SETTINGS)


def demo(run: Path | str | None = None, *, seed: int | None = None, method: str | None = None,
         n_vehicles: int | None = None, config: dict[str, Any] | None = None,
         progress: bool = True) -> Path:
    """Simulate the default data into ``run/data`` and run the whole pipeline; return the
    report's path.  ``run`` defaults to ``runs/demo``; ``seed`` (default 0) seeds the simulation
    and, when given, every stage (else the config's seeds hold); ``method`` overrides the
    inference method (default: the config's, mcmc).  Without ``config`` the defaults hold
    with :data:`DEMO_SETTINGS` (:func:`demo_config`); a ``config`` given is used as it is."""
    from mergeirl.config import set_seed
    from mergeirl.simulate import simulate_to_dir

    run = Path(run) if run is not None else DEFAULT_DEMO_RUN
    if run.exists() and not run.is_dir():
        raise InputError(f"{run}: exists and is not a folder")
    cfg = config if config is not None else demo_config()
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

