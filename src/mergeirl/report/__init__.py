"""The report stage: the thesis's figures and tables for one run, on one self-contained page.

:func:`report_run` reads whatever the run folder holds (``sections.json``,
``trajectories.parquet``, ``posterior.npz``, ``summary.json``, ``evaluation.json``, extra
``posterior_seed*.npz``) and writes ``report.html`` with every figure embedded as a base64
PNG (no external resource) and the same PNGs beside it.  A figure whose inputs are missing
is replaced by a note naming the stage to run.
"""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl import provenance
from mergeirl.errors import InputError
from mergeirl.io import read_json, write_bytes, write_text
from mergeirl.options import Options, option
from mergeirl.report import figures as F
from mergeirl.report import html as H
from mergeirl.runfolder import (
    CONFIG_TOML,
    EVALUATION_JSON,
    EXTRACT_JSON,
    MDP_JSON,
    MODEL_POSTERIOR_PREFIX,
    POSTERIOR_NPZ,
    REPORT_HTML,
    SECTIONS_JSON,
    SUMMARY_JSON,
    TRAJECTORIES,
    load_bounds,
    load_road,
    load_trajectories,
    require_run,
)
from mergeirl.statespace import StateSpace, thesis
from mergeirl.tasks import check_bounds, section_of, task_counts

__all__ = ["report_run", "ReportOptions", "EXTERNAL_RESOURCE"]

# What a self-contained page must not hold: a src/href (or CSS url()) that reaches the network.
EXTERNAL_RESOURCE = re.compile(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//|url\(\s*["']?\s*(?:https?:)?//""",
                               re.IGNORECASE)


# What the page shows of extract.json (besides the dropped-frame counts).
EXTRACT_ROWS = ("rows_read", "lane_rows", "duplicates_dropped", "vehicles", "trajectories",
                "frames", "states_visited")
# The middle of the thesis's merge section (Table 3.2: 440-840 ft), drawn by gap block.
MERGE_Y = 640.0
# Rank plots show this many policy entries (those with the largest R-hat).
RANK_PLOT_ENTRIES = 6


def _npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as f:
            return {k: np.array(f[k]) for k in f.files}
    except Exception as exc:  # numpy raises several types for a corrupt file
        raise InputError(f"{path}: cannot read ({exc})") from None


def _json(path: Path) -> dict[str, Any] | None:
    return read_json(path) if path.exists() else None


def _statespace(run: Path) -> StateSpace:
    meta = _json(run / MDP_JSON)
    return StateSpace.from_dict(meta["statespace"]) if meta and "statespace" in meta else thesis()


def model_posteriors(run: Path) -> dict[str, dict[str, np.ndarray]]:
    """The latest posterior of each model fitted in the run (``posterior_model-NAME.npz``,
    written by :func:`mergeirl.inference.infer_run` beside ``posterior.npz``)."""
    out = {}
    for p in sorted(run.glob(f"{MODEL_POSTERIOR_PREFIX}*.npz")):
        out[p.stem.removeprefix(MODEL_POSTERIOR_PREFIX)] = _npz(p)
    return out


def _runs(run: Path, post: dict[str, np.ndarray] | None) -> list[tuple[str, np.ndarray]]:
    """Policies of independent runs: extra posterior_seed*.npz files (with the main one), else
    the per-chain means ``policy_chains`` of an MCMC posterior."""
    extra = sorted(p for p in run.glob("posterior_*.npz")
                   if p.name != POSTERIOR_NPZ and not p.stem.startswith(MODEL_POSTERIOR_PREFIX))
    runs: list[tuple[str, np.ndarray]] = []
    if extra and post is not None and "policy" in post:
        runs.append(("main", post["policy"]))
        for p in extra:
            d = _npz(p)
            if "policy" in d and d["policy"].shape == post["policy"].shape:
                runs.append((p.stem.removeprefix("posterior_"), d["policy"]))
    if len(runs) < 2 and post is not None and "policy_chains" in post:
        runs = [(f"chain {k}", pc) for k, pc in enumerate(post["policy_chains"])]
    return runs if len(runs) >= 2 else []


def merge_section_of(bounds: np.ndarray, y: float = MERGE_Y) -> int:
    """The section holding road position ``y`` (default the middle of the thesis's merge
    section, 440-840 ft), else the middle section."""
    m = int(section_of(np.array([y]), bounds)[0])
    return m if m >= 0 else len(bounds) // 2


def _say(progress: bool, msg: str) -> None:
    if progress:
        sys.stderr.write(msg + "\n")


@dataclass(frozen=True)
class ReportOptions(Options):
    """``[report]``: how the figures are drawn."""

    TABLE = "report"

    dpi: int = option(110, ge=1, le=1200, help="figure resolution in dots per inch")
    merge_section: int | None = option(None, ge=0, metavar="M",
                                       help="section drawn by gap block (Fig 4.11; unset: "
                                            "the one holding 640 ft)")


@provenance.stage("report", ReportOptions)
def report_run(run: Path | str, *, options: ReportOptions | None = None, progress: bool = True,
               **overrides: Any) -> Path:
    """Write ``report.html`` (and the PNGs beside it) for the run folder; return its path.

    The settings are ``options`` (default :class:`ReportOptions`'s) with ``overrides``
    (``dpi``, ``merge_section``) replacing them; a bad value raises InputError naming the
    option.  ``merge_section`` picks the section drawn by gap block (Fig 4.11); default:
    the one holding 640 ft, the middle of the thesis's merge section.
    """
    opts = ReportOptions.make(overrides, label=str, base=options or ReportOptions())
    dpi, merge_section = opts.dpi, opts.merge_section
    run = require_run(run)
    t0 = time.perf_counter()
    ss = _statespace(run)
    sections = _json(run / SECTIONS_JSON)
    summary = _json(run / SUMMARY_JSON)
    evaluation = _json(run / EVALUATION_JSON)
    extract = _json(run / EXTRACT_JSON)
    post = _npz(run / POSTERIOR_NPZ) if (run / POSTERIOR_NPZ).exists() else None
    traj = load_trajectories(run) if (run / TRAJECTORIES).exists() else None
    bounds = check_bounds(post["bounds"]) if post is not None and "bounds" in post else load_bounds(run)
    names = F.section_names(bounds)
    traj_counts = task_counts(traj, bounds, ss.n_states, ss.n_actions) if traj is not None else None
    # States seen: in the counts the posterior was fitted to, else in the trajectories.
    counts = post.get("counts") if post is not None else None
    if counts is None or counts.shape != (len(bounds), ss.n_states, ss.n_actions):
        counts = traj_counts[0] if traj_counts is not None else None
    seen = counts.sum(axis=2) > 0 if counts is not None else None
    grey = " Grey rows: states never visited in that section." if seen is not None else ""
    pngs: list[str] = []

    def fig(fig_obj: Any, name: str, title: str, caption: str) -> str:
        png = F.png_bytes(fig_obj, dpi=dpi)
        write_bytes(run / f"{name}.png", png)
        pngs.append(f"{name}.png")
        _say(progress, f"report: {name}.png")
        return H.figure(png, title, caption, f"{name}.png")

    blocks: list[tuple[str, str, str]] = []

    # -- data (Ch. 2) -----------------------------------------------------------------------------
    if extract:
        rows = [(k, v) for k, v in H.flatten(extract) if k in EXTRACT_ROWS or k.startswith("dropped.")]
        body = H.table(["quantity", "value"], rows)
        inputs = (extract.get("config") or {}).get("inputs") or []
        body += f"<p>Inputs: {H.esc(', '.join(map(str, inputs)) or '?')}</p>"
        blocks.append(("data", "Data (Ch. 2)", body))

    # -- sections (Ch. 3) -------------------------------------------------------------------------
    body = ""
    if sections:
        body += _section_tables(sections, bounds)
    else:
        body += H.note("No sections.json: the whole road is one task (run `mergeirl sections`).")
    profile = None
    if sections and sections.get("road_profile"):
        profile = {k: np.asarray(v, dtype=float) for k, v in sections["road_profile"].items()}
    elif traj is not None:
        from mergeirl.sections import road_profile

        prof = road_profile(traj["y"].to_numpy(), traj["vel"].to_numpy(), traj["accel"].to_numpy(),
                            road=load_road(run))
        profile = {c: prof[c].to_numpy(dtype=float) for c in prof.columns}
    if profile is not None:
        raw = sections.get("raw_bounds") if sections else None
        change = sections.get("change_view") if sections else None
        body += fig(F.road_profile(profile["y"], profile["vel"], profile["accel"], bounds,
                                   np.asarray(raw) if raw else None, change),
                    "fig3_4_road_profile", "Fig 3.4",
                    "Mean velocity and mean acceleration of car A along the road; vertical lines "
                    "are the section bounds."
                    + (" Bottom: each bin's distance (Eq 3.1) from its neighbouring bins and "
                       "its noise band under vehicle resampling; a distance above the band "
                       "(dots) is a change of behaviour." if change else ""))
    else:
        body += H.note("No road profile: neither sections.json nor trajectories.parquet is present.")
    blocks.append(("sections", "Task sections (Ch. 3)", body))

    # -- posterior (Ch. 4) ------------------------------------------------------------------------
    body = ""
    if post is None:
        body += H.note("No posterior.npz: run `mergeirl infer` for the reward and policy figures.")
    else:
        method = (summary or {}).get("method", "?")
        if "reward_mean" in post:
            body += fig(F.matrices(post["reward_mean"], names, ss,
                                   f"Fig 4.8: expected rewards per section ({method})", seen),
                        "fig4_8_rewards", "Fig 4.8",
                        "Posterior mean reward rho_m(s, a); rows are states, columns actions; "
                        "each row coloured by its own min..max (Fig 4.7)." + grey)
        if "policy" in post:
            body += fig(F.matrices(post["policy"], names, ss,
                                   f"Fig 4.10: policies per section ({method})", seen),
                        "fig4_10_policies", "Fig 4.10",
                        "The policy pi_m(a|s) used by predict and evaluate; each row coloured by "
                        "its own min..max (Fig 4.9)." + grey)
            m = merge_section_of(bounds) if merge_section is None else int(merge_section)
            if not 0 <= m < len(bounds):
                raise InputError(f"merge_section: {m} is not a section (0..{len(bounds) - 1})")
            label = names[m].replace("\n", " ")
            seen_m = None if seen is None else seen[m]
            body += fig(F.gap_blocks(post["policy"][m], ss,
                                     f"Fig 4.11: section {label}, policy by gap block", seen_m),
                        "fig4_11_merge_policy", "Fig 4.11",
                        "One panel per gap bin; within a panel relative velocity falls from >45 "
                        "to <-45 ft/s top to bottom; columns are actions." + grey)
            if "reward_mean" in post:
                body += fig(F.gap_blocks(post["reward_mean"][m], ss,
                                         f"Fig 4.11: section {label}, reward by gap block", seen_m),
                            "fig4_11_merge_reward", "Fig 4.11 (reward)",
                            "The same layout for the posterior mean reward.")
        runs = _runs(run, post)
        if runs:
            body += fig(F.runs_side_by_side(runs, bounds, ss,
                                            "Fig 4.12: policies from independent runs / chains", seen),
                        "fig4_12_runs", "Fig 4.12",
                        "Each section's policy from every independent run (or MCMC chain), side "
                        "by side: their differences are the run-to-run spread.")
        else:
            body += H.note("Fig 4.12: this run has no independent runs to compare (no "
                           "posterior_seed*.npz files and no per-chain policies).")
    models = model_posteriors(run)
    shapes = {k: v["policy"].shape for k, v in models.items() if "policy" in v}
    if len(shapes) >= 2 and len(set(shapes.values())) == 1:
        labels = list(shapes)
        body += fig(F.runs_side_by_side([(k, models[k]["policy"]) for k in labels], bounds, ss,
                                        "Policies of each model, side by side", seen),
                    "models_policies", "Models: policies",
                    "Each section's posterior mean policy under every model fitted to this "
                    "run (" + ", ".join(labels) + "), side by side." + grey)
        body += fig(F.runs_side_by_side([(k, models[k]["reward_mean"]) for k in labels], bounds,
                                        ss, "Rewards of each model, side by side", seen),
                    "models_rewards", "Models: rewards",
                    "The same for the posterior mean reward (each row coloured by its own "
                    "min..max: rewards of different models are on different scales)." + grey)
    blocks.append(("posterior", "Rewards and policies (Ch. 4)", body))

    # -- data support (Fig 5.1) -------------------------------------------------------------------
    if traj_counts is not None:
        N, n_traj = traj_counts
        body = fig(F.counts_log(N, names, ss), "fig5_1_counts", "Fig 5.1",
                   "How often each state-action pair is seen per section; gaps are zero counts.")
        body += H.table(["section", "frames", "trajectory pieces", "states seen"],
                        [(names[m].replace("\n", " "), int(N[m].sum()), int(n_traj[m]),
                          int((N[m].sum(1) > 0).sum())) for m in range(len(bounds))])
    else:
        body = H.note("No trajectories.parquet: run `mergeirl extract` for the counts figure.")
    blocks.append(("counts", "State-action counts (Fig 5.1)", body))

    # -- diagnostics and evaluation ---------------------------------------------------------------
    if summary:
        body = _diagnostics(summary)
        traces = _chain_traces(post, summary, len(bounds))
        if traces:
            from mergeirl.inference.diagnostics import FACE_RHO

            face_rho = (summary.get("diagnostics") or {}).get("face_rho", FACE_RHO)
            body += fig(F.chain_traces(traces, names), "mcmc_traces", "MCMC traces",
                        "Every chain's draws of c and, where recorded, of the number of rewards "
                        f"at the face of their simplex (rho < {face_rho:g}), per "
                        "section, with split R-hat.  Chains that mix overlap; chains at "
                        "different levels have not converged (docs/inference.md, 'What mixes and what "
                        "does not').")
        ranks = _rank_entries(post)
        if ranks is not None:
            trace, labels, rhat = ranks
            body += fig(F.rank_plots(trace, labels, rhat), "rank_plots", "Rank plots",
                        "For the policy entries whose rank-normalised R-hat is largest, each "
                        "chain's histogram of its draws' ranks among all draws (Vehtari et al. "
                        "2021).  Flat, overlapping histograms: the chains sample the same "
                        "distribution.")
        body += _scales(summary)
    else:
        body = H.note("No summary.json: run `mergeirl infer`.")
    blocks.append(("diagnostics", "Inference diagnostics", body))
    body = _evaluation(evaluation) if evaluation else H.note(
        "No evaluation.json: run `mergeirl evaluate` for held-out scores.")
    if evaluation and evaluation.get("curve"):
        body += fig(F.learning_curve(evaluation["curve"]), "learning_curve", "Learning curve",
                    "Every model trained on 2, 5, 10, 25 and 100% of the training vehicles and "
                    "scored on the same held-out vehicles (log-likelihood per step, +-2 "
                    "standard errors over vehicles).  Where data are thin a model that "
                    "generalises stays close to the truth; counting (bc) falls away.")
    cal = (evaluation or {}).get("calibration") or {}
    if any(e.get("coverage_90") is not None for e in (cal.get("by_model") or {}).values()):
        body += fig(F.calibration(cal["by_model"]), "calibration", "Calibration",
                    "Coverage of each sampled model's central 50% and 90% posterior predictive "
                    f"intervals for the action frequencies and P(brake) of held-out cells "
                    f"(at least {H.fmt(cal.get('min_frames', 20))} frames; dashed: nominal), "
                    "and the randomised PIT histogram of the lead model (flat: calibrated).")
    blocks.append(("evaluation", "Held-out evaluation", body))
    if (run / CONFIG_TOML).exists():
        blocks.append(("config", "Configuration", f"<pre>{H.esc((run / CONFIG_TOML).read_text())}</pre>"))

    intro = (f"<p>Run folder <code>{H.esc(run.resolve())}</code>: {len(bounds)} section(s), "
             f"state space {H.esc(ss.name)} ({ss.n_states} states x {ss.n_actions} actions). "
             f"Figures: {H.esc(', '.join(pngs) or 'none')}.</p>")
    page = H.page("mergeirl report", intro, blocks)
    out = write_text(run / REPORT_HTML, page)
    _say(progress, f"report: {out} ({time.perf_counter() - t0:.1f} s)")
    return out


def _section_tables(sections: dict[str, Any], bounds: np.ndarray) -> str:
    """Tables 3.1/3.2: the raw split-merge sections and the sections after the adjustment rule."""
    out = ""
    raw = sections.get("raw_bounds")
    if raw:
        raw_support = sections.get("raw_support") or [None] * len(raw)
        if len(raw_support) != len(raw):
            raw_support = [None] * len(raw)
        caption = (f"Table 3.1: {len(raw)} sections found by {sections.get('method', '?')} "
                   "(before adjustment)")
        tab = H.table(["raw section", "from (ft)", "to (ft)", "length (ft)", "support"],
                      [(i, lo, hi, hi - lo, raw_support[i]) for i, (lo, hi) in enumerate(raw)],
                      caption=caption)
        # A long raw table would push the figures far down: fold it.
        out += tab if len(raw) <= 12 else H.details(caption, tab)
    support = sections.get("support") or [None] * len(bounds)
    if isinstance(support, dict):
        support = support.get("pairs") or support.get("frames") or [None] * len(bounds)
    if len(support) != len(bounds):
        support = [None] * len(bounds)
    names = F.section_names(bounds)
    out += H.table(["section", "from (ft)", "to (ft)", "length (ft)", "support"],
                   [(names[i].replace("\n", " "), lo, hi, hi - lo, support[i])
                    for i, (lo, hi) in enumerate(bounds.tolist())],
                   caption="Table 3.2: final task sections (after the adjustment rule)")
    adjust = (sections.get("config") or {}).get("adjust")
    if isinstance(adjust, dict) and adjust.get("rule"):
        params = ", ".join(f"{k} = {v}" for k, v in adjust.items() if k != "rule")
        out += f"<p>Adjustment rule ({H.esc(params)}): {H.esc(adjust['rule'])}.</p>"
    return out


def _chain_traces(post: dict[str, np.ndarray] | None, summary: dict[str, Any],
                  n_sections: int) -> list[tuple[str, np.ndarray, Any]]:
    """The MCMC traces the report draws (c, and the face count where the run has it)."""
    if post is None or "c_trace" not in post:
        return []
    diag = summary.get("diagnostics") or {}
    out = []
    for key, label, rhat in (("c_trace", "c", diag.get("c_rhat")),
                             ("face_trace", "rewards at the face", diag.get("face_count_rhat"))):
        tr = post.get(key)
        if tr is not None and tr.ndim == 3 and tr.shape[2] == n_sections and tr.shape[1] > 0:
            out.append((label, tr, rhat if isinstance(rhat, list) else None))
    return out


def _diagnostics(summary: dict[str, Any]) -> str:
    head = ["method", "samples", "seed", "ess", "max_weight", "log_evidence", "seconds",
            "samples_per_second"]
    out = H.table(["quantity", "value"], [(k, summary.get(k)) for k in head])
    diag = summary.get("diagnostics")
    if isinstance(diag, dict):
        out += "<h3>Convergence</h3>" + H.key_value_table(diag)
    mc = summary.get("model_comparison")
    if isinstance(mc, dict):
        scores = mc.get("scores") or {}
        out += "<h3>Model comparison</h3>" + H.table(
            ["sections", "score", "preferred"],
            [(k, v, "yes" if str(k) == str(mc.get("preferred")) else "") for k, v in scores.items()],
            caption=f"score: {mc.get('score', '?')}")
    rest = {k: v for k, v in summary.items()
            if k not in (*head, "diagnostics", "model_comparison", "config", "mergeirl_version")}
    if rest:
        out += "<h3>Other</h3>" + H.key_value_table(rest)
    return out


def _evaluation(ev: dict[str, Any]) -> str:
    held = ev.get("heldout") or {}
    acc = ev.get("accuracy") or {}
    steps = ev.get("steps") or {}
    split = ev.get("split") or {}
    out = (f"<p>Vehicles held out from every fit: {H.fmt(split.get('test_vehicles'))} of "
           f"{H.fmt((split.get('test_vehicles') or 0) + (split.get('train_vehicles') or 0))} "
           f"(fraction {H.fmt(split.get('fraction'))}, seed {H.fmt(split.get('seed'))}); "
           f"method {H.esc(ev.get('method', '?'))}.</p>")
    out += H.table(["model", "log-likelihood per step", "accuracy", "steps"],
                   [(k, v, acc.get(k), steps.get(k)) for k, v in held.items()])
    cv = ev.get("cv")
    if isinstance(cv, dict) and cv.get("scores"):
        paired = cv.get("paired") or {}
        out += (f"<h3>Models on the same held-out vehicles ({H.fmt(cv.get('folds'))} "
                f"fold(s))</h3>")
        out += H.table(
            ["model", "log-lik per step", "se", f"minus {cv.get('best_baseline', 'baseline')}",
             "paired se"],
            [(k, v.get("loglik"), v.get("se"), (paired.get(k) or {}).get("diff"),
              (paired.get(k) or {}).get("se")) for k, v in cv["scores"].items()],
            caption="standard errors over held-out vehicles; paired: the per-vehicle "
                    "difference against the best behaviour-cloning baseline")
    unseen = ev.get("unseen_cells")
    if isinstance(unseen, dict) and unseen.get("scores"):
        out += (f"<h3>Unseen cells ({H.fmt(unseen.get('cells_removed'))} of "
                f"{H.fmt(unseen.get('cells_visited'))} visited cells removed from training; "
                f"{H.fmt(unseen.get('heldout_frames'))} held-out frames)</h3>")
        mcse = (unseen.get("mcse") or {}).get("scores") or {}
        out += H.table(["model", "log-lik per step", "se", "Monte Carlo se"],
                       [(k, v.get("loglik"), v.get("se"), mcse.get(k))
                        for k, v in unseen["scores"].items()],
                       caption="se over held-out vehicles; Monte Carlo se: of the posterior "
                               "predictive's mean over the draws (0 for counting), which "
                               "in cells the prior fills can exceed the vehicles' part")
    cal = ev.get("calibration")
    if isinstance(cal, dict) and cal.get("model"):
        rows = [(name, e.get("coverage_50"), e.get("coverage_90"), e.get("brake_coverage_90"),
                 (e.get("persistence") or {}).get("observed"),
                 (e.get("persistence") or {}).get("implied"),
                 (e.get("loo") or {}).get("elpd_loo"), (e.get("loo") or {}).get("pareto_k_max"))
                for name, e in (cal.get("by_model") or {}).items()]
        out += "<h3>Calibration</h3>" + H.table(
            ["model", "coverage 50%", "coverage 90%", "P(brake) 90%", "keeps action (data)",
             "keeps action (model)", "PSIS-LOO elpd", "max Pareto k"], rows,
            caption=f"cells with at least {H.fmt(cal.get('min_frames', 20))} held-out frames; "
                    f"overdispersion phi = {H.fmt(cal.get('phi'))}")
    truth = ev.get("truth")
    if isinstance(truth, dict):
        pe = truth.get("policy_error") or {}
        out += "<h3>Against the truth</h3>" + H.table(
            ["model", "policy error (visit-weighted Hellinger)"], list(pe.items()))
        out += H.table(["quantity", "value"],
                       [("relative gap of model to truth (log-lik)", truth.get("relative_gap_to_truth")),
                        ("section-bound error (ft)", truth.get("bound_error_ft")),
                        ("section count difference", truth.get("count_difference"))])
    return out


def _rank_entries(post: dict[str, np.ndarray] | None
                  ) -> tuple[np.ndarray, list[str], list[float]] | None:
    """The traces, labels and R-hat of the monitored policy entries with the largest R-hat."""
    if post is None or "policy_trace" not in post or "monitored" not in post:
        return None
    trace = np.asarray(post["policy_trace"], dtype=np.float64)
    if trace.ndim != 3 or trace.shape[0] < 2 or trace.shape[2] == 0:
        return None
    from mergeirl.inference.diagnostics import rank_rhat

    rhat = rank_rhat(trace)
    worst = np.argsort(-rhat, kind="stable")[:RANK_PLOT_ENTRIES]
    mon = np.asarray(post["monitored"])
    labels = [f"section {mon[k, 0]}, state {mon[k, 1]}, action {mon[k, 2]}" for k in worst]
    return trace[:, :, worst], labels, [float(rhat[k]) for k in worst]


def _scales(summary: dict[str, Any]) -> str:
    """The structured model's scales: empirical-Bayes values, or their posterior."""
    scales = summary.get("scales")
    diag = (summary.get("diagnostics") or {}).get("scales") or {}
    rows = []
    if isinstance(scales, dict):
        sd = scales.get("log_sd") or {}
        how = str(scales.get("how", "empirical Bayes (fixed)"))
        for name, value in (scales.get("values") or {}).items():
            rows.append((name, f"{value:.4g}", how,
                         f"{sd[name]:.3g}" if name in sd and sd[name] is not None else "-"))
        rho = scales.get("anisotropy")
        if isinstance(rho, dict) and rho.get("value") is not None:
            rows.append(("anisotropy (gap / relvel)", f"{rho['value']:.4g}",
                         str(rho.get("how", "")),
                         f"{rho['log_sd']:.3g}" if rho.get("log_sd") is not None else "-"))
    for name, d in diag.items():
        rows.append((name, ", ".join(f"{v:.4g}" for v in d.get("mean", [])), "posterior mean",
                     ", ".join(f"{v:.3g}" for v in d.get("rhat", []))))
    if not rows:
        return ""
    return ("<h3>Scales of the structured model</h3>"
            + H.table(["scale", "value", "how", "sd of log-scale / R-hat"], rows)
            + H.note("tau near zero: one policy for the whole road (the thesis's hypothesis "
                     "in one number); a large sigma_eta against sigma_V: the choices are "
                     "explained without looking ahead; sigma_eta_d, tau_eta_d (the ordered "
                     "action prior): the action preferences' polynomial of degree d in the "
                     "acceleration, small where the preference is smooth; anisotropy: how many "
                     "times more neighbouring cells along gap agree than along relvel."))
