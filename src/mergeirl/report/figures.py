"""The thesis's figures, drawn with matplotlib's object API (Agg canvas, no pyplot state).

Each function takes arrays and returns a :class:`matplotlib.figure.Figure`;
:func:`png_bytes` renders one to PNG.  Matrices are states x actions and, as in the
thesis (Figs 4.7 and 4.9), coloured per state: each row is scaled to its own min..max.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mergeirl.statespace import StateSpace

CMAP = "viridis"
UNSEEN_GREY = "0.82"  # rows of states with no visit in that section


def row_scaled(matrix: np.ndarray) -> np.ndarray:
    """Each row (state) mapped linearly to [0, 1] by its own min..max; constant rows -> 0.5."""
    x = np.asarray(matrix, dtype=np.float64)
    lo = x.min(axis=-1, keepdims=True)
    span = x.max(axis=-1, keepdims=True) - lo
    return np.where(span > 0, (x - lo) / np.where(span > 0, span, 1.0), 0.5)


def _shown(matrix: np.ndarray, seen: np.ndarray | None) -> np.ma.MaskedArray:
    """Row-scaled matrix with the rows of unvisited states masked (drawn grey)."""
    scaled = row_scaled(matrix)
    mask = np.zeros(scaled.shape, dtype=bool)
    if seen is not None:
        mask[~np.asarray(seen, dtype=bool)] = True
    return np.ma.masked_array(scaled, mask)


def _cmap():  # type: ignore[no-untyped-def]
    from matplotlib import colormaps

    return colormaps[CMAP].with_extremes(bad=UNSEEN_GREY)


def section_names(bounds: np.ndarray) -> list[str]:
    """'section m (lo-hi ft)', with the thesis's task names when there are three sections."""
    names = ["pre-merge", "merge", "post-merge"] if len(bounds) == 3 else [None] * len(bounds)
    out = []
    for m, ((lo, hi), nm) in enumerate(zip(bounds, names, strict=True)):
        label = f"{m}: {lo:g}-{hi:g} ft"
        out.append(f"{label}\n{nm}" if nm else label)
    return out


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """The figure as PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def road_profile(y: np.ndarray, vel: np.ndarray, accel: np.ndarray, bounds: np.ndarray,
                 raw_bounds: np.ndarray | None = None,
                 change: dict[str, Any] | None = None) -> Figure:
    """Fig 3.4: mean velocity and mean acceleration of car A along the road, with the
    section bounds (solid; the raw split-merge bounds dashed, when given).  With ``change``
    (``sections.json``'s ``change_view``: ``y``, ``distance``, ``band``) a third panel shows
    each bin's Eq 3.1 distance from its neighbours and its vehicle-resampling noise band,
    so that one sees whether the bounds sit where behaviour changes."""
    fig = Figure(figsize=(9, 7.5 if change else 5.5))
    axes = fig.subplots(3 if change else 2, 1, sharex=True)
    ax_v, ax_a = axes[0], axes[1]
    ax_v.plot(y, vel, color="tab:blue", lw=1)
    ax_v.set_ylabel("mean velocity (ft/s)")
    ax_a.plot(y, accel, color="tab:red", lw=1)
    ax_a.axhline(0.0, color="0.6", lw=0.5)
    ax_a.set_ylabel("mean acceleration (ft/s$^2$)")
    if change:
        ax_c = axes[2]
        cy = np.asarray(change["y"], dtype=float)
        dist = np.asarray([np.nan if v is None else v for v in change["distance"]], dtype=float)
        band = np.asarray([np.nan if v is None else v for v in change["band"]], dtype=float)
        ax_c.fill_between(cy, 0.0, band, color="0.85", step="mid",
                          label=f"noise band ({100 * change.get('level', 0.95):g}% of vehicle "
                                f"resampling)")
        ax_c.step(cy, dist, where="mid", color="tab:purple", lw=1.2,
                  label="distance from the neighbouring bins (Eq 3.1)")
        above = dist > band
        ax_c.plot(cy[above], dist[above], "o", color="tab:purple", ms=3)
        ax_c.set_ylabel(f"change per {change.get('bin_ft', 50):g} ft")
        ax_c.legend(fontsize=7, loc="upper left", frameon=False)
    axes[-1].set_xlabel("road position y (ft)")
    for ax in axes:
        if raw_bounds is not None:
            for x in np.asarray(raw_bounds)[1:, 0]:
                ax.axvline(x, color="0.5", ls="--", lw=0.6, alpha=0.6)
        for x in np.asarray(bounds)[1:, 0]:
            ax.axvline(x, color="black", lw=1.2)
    ax_v.set_title("Fig 3.4: lane-6 profile along the road (solid: section bounds"
                   + ("; dashed: before adjustment)" if raw_bounds is not None else ")"), fontsize=9)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.94, bottom=0.08, hspace=0.08)
    return fig


def _gap_ticks(ax, ss: StateSpace, labels: bool) -> None:  # type: ignore[no-untyped-def]
    """Gap-block labels on the y axis (only where ``labels``: the axes share their ticks)."""
    R = ss.n_relvel
    if labels:
        ax.set_yticks(np.arange(ss.n_gap) * R + (R - 1) / 2)
        ax.set_yticklabels(ss.gap_labels(), fontsize=6)
    else:
        ax.tick_params(labelleft=False)
    for k in range(1, ss.n_gap):
        ax.axhline(k * R - 0.5, color="white", lw=0.4)


def matrices(arrays: np.ndarray, names: Sequence[str], ss: StateSpace, title: str,
             seen: np.ndarray | None = None) -> Figure:
    """Figs 4.8/4.10: one states x actions panel per matrix (e.g. per section), rows scaled
    per state.  Rows are grouped in gap blocks of ``n_relvel`` relative-velocity rows;
    ``seen`` (panels x states, bool) greys out the states never visited."""
    arrays = np.asarray(arrays)
    n = arrays.shape[0]
    width = 1.8 + 1.5 * n
    fig = Figure(figsize=(width, 9))
    axes = np.atleast_1d(fig.subplots(1, n, sharey=True))  # type: ignore[call-overload]
    fig.subplots_adjust(left=1.2 / width, right=1 - 0.7 / width, top=0.93, bottom=0.1, wspace=0.12)
    im = None
    for k, ax in enumerate(axes):
        im = ax.imshow(_shown(arrays[k], None if seen is None else seen[k]), aspect="auto",
                       cmap=_cmap(), vmin=0, vmax=1,
                       interpolation="nearest")
        ax.set_title(names[k], fontsize=8)
        ax.set_xticks(np.arange(ss.n_actions))
        ax.set_xticklabels(ss.action_labels(), rotation=90, fontsize=6)
        _gap_ticks(ax, ss, labels=(k == 0))
    axes[0].set_ylabel("state (gap block, ft; relvel from >45 to <-45 within a block)", fontsize=7)
    fig.suptitle(title, fontsize=10)
    if im is not None:
        cax = fig.add_axes((1 - 0.6 / width, 0.3, 0.12 / width, 0.4))
        cb = fig.colorbar(im, cax=cax)
        cb.set_ticks([0, 0.5, 1])
        cb.set_ticklabels(["min", "mid", "max"], fontsize=7)
    return fig


def gap_blocks(matrix: np.ndarray, ss: StateSpace, title: str,
               seen: np.ndarray | None = None) -> Figure:
    """Fig 4.11: one section's matrix laid out by gap block: one small panel per gap bin,
    each ``n_relvel`` relative-velocity rows (from >45 down to <-45 ft/s) x actions;
    ``seen`` (states, bool) greys out the states never visited."""
    matrix = np.asarray(matrix)
    G, R = ss.n_gap, ss.n_relvel
    cols = int(np.ceil(G / 2))
    fig = Figure(figsize=(1.35 * cols + 1, 5.8))
    axes = np.atleast_2d(fig.subplots(2, cols)).ravel()
    scaled = _shown(matrix, seen)
    cmap = _cmap()
    rl = ss.relvel_labels()
    for g, ax in enumerate(axes):
        if g >= G:
            ax.axis("off")
            continue
        ax.imshow(scaled[g * R:(g + 1) * R], aspect="auto", cmap=cmap, vmin=0, vmax=1,
                  interpolation="nearest")
        ax.set_title(f"gap {ss.gap_labels()[g]}", fontsize=7)
        ax.set_xticks(np.arange(ss.n_actions))
        ax.set_xticklabels([str(a) for a in range(ss.n_actions)], fontsize=5)
        ax.set_yticks(np.arange(R))
        ax.set_yticklabels(rl if g % cols == 0 else [], fontsize=5)
    acts = ss.action_labels()
    fig.suptitle(f"{title}  (actions 0-{ss.n_actions - 1}: {acts[0]} ... {acts[-1]})", fontsize=9)
    # Fixed margins: tight_layout over 14 panels costs more than drawing them.
    fig.subplots_adjust(left=0.07, right=0.99, top=0.9, bottom=0.05, wspace=0.15, hspace=0.3)
    return fig


def runs_side_by_side(runs: Sequence[tuple[str, np.ndarray]], bounds: np.ndarray, ss: StateSpace,
                      title: str, seen: np.ndarray | None = None) -> Figure:
    """Fig 4.12: the same section's policy from independent runs (or chains) side by side,
    grouped by section, so that the run-to-run spread is visible; ``seen`` (sections x
    states, bool) greys out the states never visited."""
    M, R = len(bounds), len(runs)
    group = 0.75 * R + 0.4  # inches per section
    label = 0.9  # inches for the gap labels left of the first group
    fig = Figure(figsize=(label + group * M, 8.5))
    ratios = [label + group] + [group] * (M - 1)
    subs = np.atleast_1d(fig.subfigures(1, M, wspace=0.0, width_ratios=ratios))  # type: ignore[arg-type]
    names = section_names(np.asarray(bounds))
    for m, sub in enumerate(subs):
        axes = np.atleast_1d(sub.subplots(1, R, sharey=True))
        left = (label + 0.1) / ratios[m] if m == 0 else 0.1 / ratios[m]
        sub.subplots_adjust(left=left, right=1 - 0.3 / ratios[m], top=0.9, bottom=0.02, wspace=0.08)
        if m > 0:
            axes[0].set_yticks([])
        sub.suptitle(names[m].replace("\n", " "), fontsize=8, y=0.96)
        for r, (label, pol) in enumerate(runs):  # type: ignore[assignment]
            ax = axes[r]
            ax.imshow(_shown(np.asarray(pol)[m], None if seen is None else seen[m]),
                      aspect="auto", cmap=_cmap(), vmin=0, vmax=1,
                      interpolation="nearest")
            ax.set_title(label, fontsize=6)
            ax.set_xticks([])
            _gap_ticks(ax, ss, labels=(m == 0 and r == 0))
    fig.suptitle(title, fontsize=10)
    return fig


def chain_traces(traces: Sequence[tuple[str, np.ndarray, Sequence[float | None] | None]],
                 names: Sequence[str]) -> Figure:
    """MCMC traces, one row per quantity and one column per section: every chain's draws
    (``trace`` is chains x draws x sections), with the split R-hat of that section in the
    panel title where ``rhat`` gives it.  Chains that mix overlap; chains that do not sit
    at different levels."""
    rows, M = len(traces), len(names)
    fig = Figure(figsize=(max(6.0, 3.2 * M), 2.0 * rows + 0.7))
    axes = fig.subplots(rows, M, squeeze=False)
    for i, (label, trace, rhat) in enumerate(traces):
        trace = np.asarray(trace, dtype=np.float64)
        for m in range(M):
            ax = axes[i, m]
            for k in range(trace.shape[0]):
                ax.plot(trace[k, :, m], lw=0.7, label=f"chain {k}")
            r = None if rhat is None or m >= len(rhat) else rhat[m]
            ax.set_title(f"{names[m].splitlines()[0]}: {label}"
                         + ("" if r is None else f"  (R-hat {r:.3g})"), fontsize=7)
            ax.tick_params(labelsize=6)
            if i == rows - 1:
                ax.set_xlabel("draw", fontsize=7)
    axes[0, 0].legend(fontsize=6, loc="best")
    fig.suptitle("MCMC chains after warm-up", fontsize=9)
    fig.subplots_adjust(left=0.07, right=0.99, top=0.86, bottom=0.12, wspace=0.25, hspace=0.55)
    return fig


def counts_log(N: np.ndarray, names: Sequence[str], ss: StateSpace) -> Figure:
    """Fig 5.1: state-action counts of each section on a log scale (index s * A + a); zero
    counts leave gaps, as in the thesis."""
    N = np.asarray(N, dtype=np.float64)
    M = N.shape[0]
    fig = Figure(figsize=(10, 1.9 * M + 0.8))
    axes = np.atleast_1d(fig.subplots(M, 1, sharex=True, squeeze=False)[:, 0])
    x = np.arange(N.shape[1] * N.shape[2])
    for m, ax in enumerate(axes):
        c = N[m].ravel()
        nz = c > 0
        ax.vlines(x[nz], 1, c[nz], color="tab:blue", lw=0.6)
        ax.set_yscale("log")
        ax.set_ylim(0.8, max(10.0, c.max() * 1.5))
        ax.set_ylabel("count", fontsize=8)
        seen = int((N[m].sum(axis=1) > 0).sum())
        ax.set_title(f"section {names[m].splitlines()[0]}: {int(c.sum())} frames, "
                     f"{seen}/{ss.n_states} states seen, {int(nz.sum())}/{c.size} state-actions seen",
                     fontsize=8)
        for k in range(1, ss.n_gap):
            ax.axvline(k * ss.n_relvel * ss.n_actions - 0.5, color="0.85", lw=0.5)
    axes[-1].set_xlabel(f"state-action index (state * {ss.n_actions} + action; grey lines: gap blocks)")
    fig.suptitle("Fig 5.1: state-action counts per section (log scale)", fontsize=10,
                 y=1 - 0.15 / fig.get_figheight(), va="top")
    fig.subplots_adjust(left=0.07, right=0.99, top=1 - 0.75 / fig.get_figheight(),
                        bottom=0.45 / fig.get_figheight(), hspace=0.45)
    return fig


def rank_plots(trace: np.ndarray, labels: Sequence[str], rhat: Sequence[float],
               bins: int = 20) -> Figure:
    """Rank plots (Vehtari et al. 2021, Sec. 4.2): for each quantity, the histogram of each
    chain's draws' ranks among all chains' draws.  Chains that sample the same distribution
    give flat, overlapping histograms; a chain stuck high or low shows as a slope.
    ``trace`` is (chains, draws, K)."""
    from scipy.stats import rankdata

    trace = np.asarray(trace, dtype=np.float64)
    C, D, K = trace.shape
    cols = min(K, 3)
    rows = -(-K // cols)
    fig = Figure(figsize=(3.3 * cols, 2.1 * rows + 0.6))
    axes = fig.subplots(rows, cols, squeeze=False)
    edges = np.linspace(0, C * D, bins + 1)
    for k in range(rows * cols):
        ax = axes[k // cols, k % cols]
        if k >= K:
            ax.set_visible(False)
            continue
        ranks = rankdata(trace[:, :, k].ravel()).reshape(C, D)
        for c in range(C):
            ax.stairs(np.histogram(ranks[c], edges)[0], edges, lw=0.9, label=f"chain {c}")
        ax.axhline(D / bins, color="0.4", lw=0.6, ls="--")
        ax.set_title(f"{labels[k]}  (R-hat {rhat[k]:.3g})", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_yticks([])
    axes[0, 0].legend(fontsize=6, loc="best")
    fig.suptitle("Rank plots of the policy entries with the largest R-hat (flat = mixing)",
                 fontsize=9)
    fig.subplots_adjust(left=0.04, right=0.99, top=0.86, bottom=0.08, wspace=0.15, hspace=0.6)
    return fig


def learning_curve(curve: Sequence[dict[str, Any]],
                   order: Sequence[str] = ("truth", "structured", "smooth_bc", "thesis", "bc",
                                           "bc_pooled", "uniform")) -> Figure:
    """Held-out log-likelihood per step against the number of training vehicles, every model
    with +-2 standard errors over held-out vehicles (issue 15's learning curve)."""
    fig = Figure(figsize=(7.5, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    x = np.array([row["vehicles"] for row in curve], dtype=float)
    names = [n for n in order if n in curve[0]["scores"]] + [
        n for n in curve[0]["scores"] if n not in order]
    for k, name in enumerate(names):
        y = np.array([row["scores"][name]["loglik"] for row in curve], dtype=float)
        se = np.array([row["scores"][name]["se"] or 0.0 for row in curve], dtype=float)
        style: dict[str, Any] = {"truth": {"color": "k", "ls": "--"},
                                 "uniform": {"color": "0.6", "ls": ":"}}.get(
            name, {})
        ax.errorbar(x * (1 + 0.015 * (k - len(names) / 2)), y, yerr=2 * se, marker="o", ms=3,
                    capsize=2, label=name, **style)
    ax.set_xscale("log")
    ax.set_xlabel("training vehicles")
    ax.set_ylabel("held-out log-likelihood per step")
    lo = min(row["scores"][n]["loglik"] for row in curve for n in names if n != "uniform")
    hi = max(row["scores"][n]["loglik"] for row in curve for n in names)
    ax.set_ylim(lo - 0.1 * (hi - lo + 1e-9), hi + 0.1 * (hi - lo + 1e-9))
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Learning curve (error bars: 2 standard errors over held-out vehicles)",
                 fontsize=9)
    fig.tight_layout()
    return fig


def calibration(by_model: dict[str, dict[str, Any]]) -> Figure:
    """Left: each sampled model's coverage of its central 50% and 90% posterior predictive
    intervals on held-out cells against the nominal levels; right: the lead model's
    randomised PIT histogram (flat when calibrated)."""
    fig = Figure(figsize=(8.5, 3.4))
    FigureCanvasAgg(fig)
    ax, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    sampled = [(n, e) for n, e in by_model.items() if e.get("coverage_90") is not None]
    w = 0.8 / max(len(sampled), 1)
    for k, (name, e) in enumerate(sampled):
        vals = [e["coverage_50"], e["coverage_90"], e["brake_coverage_50"], e["brake_coverage_90"]]
        ax.bar(np.arange(4) + (k - (len(sampled) - 1) / 2) * w, vals, width=w, label=name)
    for j, level in enumerate((0.5, 0.9, 0.5, 0.9)):
        ax.hlines(level, j - 0.45, j + 0.45, color="k", ls="--", lw=1)
    ax.set_xticks(range(4), ["actions 50%", "actions 90%", "P(brake) 50%", "P(brake) 90%"],
                  fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("coverage on held-out cells")
    ax.legend(fontsize=7)
    if sampled:
        name, e = sampled[0]
        h = np.asarray(e.get("pit_histogram") or [], dtype=float)
        if h.size:
            ax2.bar((np.arange(h.size) + 0.5) / h.size, h / h.sum() * h.size, width=1 / h.size,
                    color="C0", edgecolor="w")
            ax2.axhline(1.0, color="k", ls="--", lw=1)
        ax2.set_title(f"{name}: PIT of the held-out frequencies", fontsize=9)
        ax2.set_xlabel("randomised PIT")
        ax2.set_ylabel("density")
    fig.tight_layout()
    return fig
