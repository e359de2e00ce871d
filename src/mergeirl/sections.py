"""Task sections along the road (thesis Ch. 3) and the road profile of Fig 3.4.

Car A's road, 0-1200 ft (the default road window), is cut into *atomic sections*
("atoms") of 2.5 ft, each holding its per-state action counts ``counts[atom, state,
action]`` (:func:`atom_counts`).
Two methods group the atoms into contiguous task sections:

* :func:`split_merge` -- the thesis's split-and-merge clustering (Sec. 3.1) with the
  distance of Eq 3.1 averaged over states, split threshold ``epsilon = 0.2`` and merge
  threshold ``delta = 0.32``, exactly as DESIGN.md "Sections" states; its raw clusters are
  the analogue of Table 3.1, and a stated rule turns them into the analogue of Table 3.2
  instead of the thesis's hand edit: :func:`adjust` (minimum length, minimum support), then
  :func:`merge_indistinct` (merge neighbours that a vehicle-resampling test,
  :func:`neighbour_test`, cannot tell apart).
* :func:`segment` -- a method with no hand-set threshold: the optimal segmentation of the
  atoms by dynamic programming, maximising the multinomial log-likelihood of the action
  given the state in each section, for every number of sections K = 1..max_sections, with
  K chosen by the data (held-out log-likelihood over vehicle folds with the
  one-standard-error rule, :func:`one_se_k`, or a BIC penalty); the stage allows no
  section shorter than 50 ft.

The neighbour test's default null (``null="scan"``) re-runs the choice of the cut on
every draw, so its p-value accounts for split-merge having cut where the data differ most.
:func:`road_profile` gives the data of Fig 3.4, :func:`change_view` an independent view of
where behaviour changes (each 50 ft bin's distance from its neighbours, with a
vehicle-resampling noise band), and :func:`sections_run` is the run-folder stage that
writes ``sections.json``, on the road window the run was extracted with (0-1200 ft by
default, extract's ``--road``).

Unseen states (how Eq 3.1 is averaged over states)
--------------------------------------------------
A section with no frame in state s has no action distribution there, and Eq 3.1 is a
distance between two distributions.  The default rule ``unseen="drop"`` therefore averages
the per-state Hellinger distance over the states seen on **both** sides -- the literal
"average of Hellinger distances between corresponding states of both sections" (Sec. 3.1);
two sections that share no state are at distance NaN.  Imputing the missing side was
rejected: a uniform distribution adds a distance that measures the imputation, not the
drivers, and the pooled one gives distance 0, which is the ``unseen="zero"`` rule: the
mean over all S states with 0 for a state unseen on either side.  That rule shrinks the
distance of a sparse atom by the share of states it has seen, so its thresholds measure
data density as much as behaviour; ``unseen="pairs"`` weights each shared state by the
smaller of its two counts (in a spread: by the atom's count), i.e. averages over
state-action pairs.  In a spread (atom versus its cluster's pooled distribution) the pooled
side has seen every state the atom has, so "seen on both sides" means "seen in the atom".
Atoms with no data are left out of a spread's average over atoms (no evidence either way);
a cluster with no data has spread 0.

How noisy a 2.5 ft atom is, and so in which window split-merge can tell tasks apart
(measured figures: docs/sections.md, from ``benchmarks/bench_sections.py``): the spread of
a cluster with one policy is far from 0, near delta, so split-merge separates tasks only
where one task's noise spread is below delta and a union across a task bound is above it;
:func:`merge_indistinct` removes cuts that a vehicle-resampling test cannot tell apart, and
:func:`segment` has no such threshold.  The stage's options and their defaults are
:class:`SectionsOptions`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mergeirl import provenance
from mergeirl.errors import InputError
from mergeirl.options import OptionError, Options, option

ROAD = (0.0, 1200.0)  # ft, thesis Sec. 3.1
ATOM = 2.5  # ft, thesis Sec. 3.1
EPSILON = 0.2  # split threshold, thesis Sec. 3.1
DELTA = 0.32  # merge threshold, thesis Sec. 3.1
MIN_LENGTH_FT = 50.0
TEST_LEVEL = 0.01  # merge_indistinct: neighbours with a larger p-value are merged (see there)
N_DRAWS = 200  # merge_indistinct: null draws per test
UNSEEN_RULES = ("zero", "drop", "pairs")
_RULE_CODE = {"drop": 0, "zero": 1, "pairs": 2}  # for the compiled kernels
CRITERIA = ("heldout", "bic")
METHODS = ("splitmerge", "segment")
K_RULES = ("1se", "best")  # segment: how K is taken from the held-out scores
TEST_NULLS = ("scan", "fixed")  # merge_indistinct: the neighbour test's null
SCAN_CUTS = 96  # neighbour_test, null="scan": most candidate cuts scanned per pair
CHANGE_BIN_FT = 50.0  # change_view: bin width in ft
CHANGE_N_BOOT = 200  # change_view: vehicle-resampling draws per bin
CHANGE_LEVEL = 0.95  # change_view: quantile of the noise band

ADJUST_RULE = (
    "while more than one section violates length < min_length_ft or support < min_support "
    "(state-action pairs), take the violating section with the smallest support (ties: the "
    "shorter, then the leftmost) and merge it into a neighbour: the only neighbour at either "
    "end of the road, otherwise the neighbour at the smaller Eq 3.1 distance (into='closest') "
    "or always the previous one (into='previous', which turns Table 3.1 into Table 3.2)")

TEST_RULE = (
    "then, while some pair of neighbouring sections has a p-value above level (test: Eq 3.1 "
    "distance against random splits of the same vehicles, n_draws draws), merge the pair with "
    "the largest p-value; level 0 switches this off")

SCAN_RULE = (
    "null 'scan': each null draw shifts every vehicle's sequence of (state, action) pairs "
    "inside the two sections circularly along its own path by a random number of frames, "
    "then re-chooses the cut where the resampled data differ most: the largest Eq 3.1 "
    "distance over every candidate cut leaving both sides at least min_length_ft (at most 96, "
    "evenly spaced, the chosen cut among them); the chosen cut's distance is compared with "
    "that maximum, so the p-value accounts for the cut having been chosen where the data "
    "differ most")

K_RULE_TEXT = (
    "1se: the smallest K whose held-out score is within one standard error of the best K's, "
    "the standard error of the difference being sqrt(F) times the standard deviation over "
    "the F vehicle folds of the per-fold score differences (paired by fold)")


def _njit(fn):  # numba is a dependency; the fallback keeps the module importable without it
    try:
        from numba import njit
    except ImportError:  # pragma: no cover
        return fn
    return njit(cache=True, nogil=True)(fn)


# --------------------------------------------------------------------------------------------
# atoms
# --------------------------------------------------------------------------------------------

def n_atoms_of(road: tuple[float, float] = ROAD, atom: float = ATOM) -> int:
    """Number of atoms of length ``atom`` that tile ``road`` exactly (an error otherwise)."""
    lo, hi = float(road[0]), float(road[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise InputError(f"road: must be two finite numbers lo < hi, got {list(road)}")
    if not (math.isfinite(atom) and atom > 0):
        raise InputError(f"atom: must be a positive length in ft, got {atom}")
    n = (hi - lo) / atom
    if n < 1 or abs(n - round(n)) > 1e-6:
        raise InputError(f"atom: {atom} ft does not tile the road {[lo, hi]} into whole atoms")
    return int(round(n))


def atom_index(y: Any, *, road: tuple[float, float] = ROAD, atom: float = ATOM) -> np.ndarray:
    """The atom of each position (int64): ``i`` for ``[road[0] + i atom, road[0] + (i+1) atom)``,
    -1 for a position off the road or NaN."""
    n = n_atoms_of(road, atom)
    y = np.asarray(y, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        keep = (y >= road[0]) & (y < road[1])
    i = np.full(y.shape, -1, dtype=np.int64)
    i[keep] = np.minimum(((y[keep] - road[0]) // atom).astype(np.int64), n - 1)
    return i


def atom_counts(y: Any, state: Any, action: Any, n_states: int, n_actions: int, *,
                road: tuple[float, float] = ROAD, atom: float = ATOM) -> np.ndarray:
    """Per-atom state-action counts ``counts[atom, s, a]`` (int64), thesis Sec. 3.1.

    Atom ``i`` holds positions ``[road[0] + i * atom, road[0] + (i + 1) * atom)``; frames
    outside the road (or with NaN y) are not counted.  One ``np.bincount`` over all pairs.
    """
    n = n_atoms_of(road, atom)
    y = np.asarray(y, dtype=np.float64)
    s = np.asarray(state, dtype=np.int64)
    a = np.asarray(action, dtype=np.int64)
    if not (y.shape == s.shape == a.shape) or y.ndim != 1:
        raise ValueError("atom_counts: y, state and action must be 1-d arrays of one length")
    if s.size and (s.min() < 0 or s.max() >= n_states):
        raise ValueError(f"atom_counts: states must lie in 0..{n_states - 1}")
    if a.size and (a.min() < 0 or a.max() >= n_actions):
        raise ValueError(f"atom_counts: actions must lie in 0..{n_actions - 1}")
    i = atom_index(y, road=road, atom=atom)
    keep = i >= 0
    flat = (i[keep] * n_states + s[keep]) * n_actions + a[keep]
    c = np.bincount(flat, minlength=n * n_states * n_actions)
    return c.reshape(n, n_states, n_actions).astype(np.int64)


def atoms_to_ft(clusters: Sequence[tuple[int, int]], *, road: tuple[float, float] = ROAD,
                atom: float = ATOM) -> list[list[float]]:
    """Atom index ranges ``[(lo, hi), ...]`` as bounds in ft; the last bound is ``road[1]``."""
    n = n_atoms_of(road, atom)
    out = []
    for lo, hi in clusters:
        out.append([float(road[0] + lo * atom), float(road[1] if hi == n else road[0] + hi * atom)])
    return out


def check_tiling(clusters: Sequence[tuple[int, int]], n_atoms: int) -> None:
    """Raise ``ValueError`` unless ``clusters`` tile ``0..n_atoms`` with no gap or overlap."""
    if not clusters or clusters[0][0] != 0 or clusters[-1][1] != n_atoms:
        raise ValueError(f"sections do not span 0..{n_atoms}: {clusters}")
    for (lo, hi), (lo2, _) in zip(clusters, list(clusters[1:]) + [(n_atoms, None)], strict=True):
        if hi <= lo or hi != lo2:
            raise ValueError(f"sections are not contiguous and non-empty: {clusters}")


# --------------------------------------------------------------------------------------------
# Eq 3.1
# --------------------------------------------------------------------------------------------

def hellinger(p: Any, q: Any) -> np.ndarray:
    """Hellinger distance of Eq 3.1 along the last axis: ``sqrt(sum (sqrt p - sqrt q)^2 / 2)``.

    ``p`` and ``q`` are probability vectors (rows summing to 1); the result lies in [0, 1].
    Computed as ``sqrt(1 - sum sqrt(p q))`` (equal for normalised rows), clipped at 0.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    bc = np.sqrt(p * q).sum(-1)
    return np.sqrt(np.clip(1.0 - bc, 0.0, None))


def _sqrt_dist(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Square roots of the per-state action distributions and the per-state totals."""
    n_s = counts.sum(-1)
    p = np.divide(counts, n_s[..., None], out=np.zeros(counts.shape), where=n_s[..., None] > 0)
    return np.sqrt(p), n_s


def _mean_over_states(h: np.ndarray, seen: np.ndarray, unseen: str,
                      weight: np.ndarray | None = None) -> np.ndarray:
    """Average per-state distances ``h[..., S]`` by the unseen-state rule (module docstring)."""
    hs = np.where(seen, h, 0.0).sum(-1)
    if unseen == "zero":
        return hs / h.shape[-1]
    if unseen == "pairs":
        w = np.where(seen, weight, 0.0)  # type: ignore[arg-type]
        ws = w.sum(-1)
        return np.divide((h * w).sum(-1), ws, out=np.full(hs.shape, np.nan), where=ws > 0)
    k = seen.sum(-1)
    return np.divide(hs, k, out=np.full(hs.shape, np.nan), where=k > 0)


def section_distance(counts_a: Any, counts_b: Any, *, unseen: str = "drop") -> float:
    """Distance between two sections: Eq 3.1 per state, averaged over states.

    ``counts_a``/``counts_b`` are (S, A) state-action counts.  A state unseen on either side
    is left out (``unseen="drop"``, default; NaN when no state is seen on both sides),
    contributes 0 over a denominator of all S states (``unseen="zero"``), or the shared
    states are weighted by the smaller of their two counts (``unseen="pairs"``).  See the
    module docstring.
    """
    _check_unseen(unseen)
    sa, na = _sqrt_dist(np.asarray(counts_a, dtype=np.float64))
    sb, nb = _sqrt_dist(np.asarray(counts_b, dtype=np.float64))
    h = np.sqrt(np.clip(1.0 - (sa * sb).sum(-1), 0.0, None))
    return float(_mean_over_states(h, (na > 0) & (nb > 0), unseen, np.minimum(na, nb)))


def _check_unseen(unseen: str) -> None:
    if unseen not in UNSEEN_RULES:
        raise InputError(f"unseen: must be one of {list(UNSEEN_RULES)}, got {unseen!r}")


class _Atoms:
    """Precomputed per-atom square-root distributions and cumulative counts for fast spreads."""

    def __init__(self, counts: np.ndarray, unseen: str) -> None:
        c = np.asarray(counts)
        if c.ndim != 3:
            raise ValueError(f"counts must be (n_atoms, S, A), got shape {c.shape}")
        if np.any(c < 0):
            raise ValueError("counts must be non-negative")
        self.counts = c.astype(np.float64)
        self.sqrt_p, self.n_s = _sqrt_dist(self.counts)
        self.seen = self.n_s > 0
        self.has_data = self.seen.any(-1)
        self.cum = np.concatenate([np.zeros((1,) + c.shape[1:]), np.cumsum(self.counts, 0)])
        self.unseen = unseen
        self.n = c.shape[0]
        self._spread: dict[tuple[int, int], float] = {}  # rounds revisit the same clusters

    def pooled(self, lo: int, hi: int) -> np.ndarray:
        return self.cum[hi] - self.cum[lo]

    def distances(self, lo: int, hi: int) -> np.ndarray:
        """Eq 3.1 distance of each atom in ``[lo, hi)`` from the cluster's pooled distribution."""
        sq_pool, _ = _sqrt_dist(self.pooled(lo, hi))
        bc = np.einsum("ksa,sa->ks", self.sqrt_p[lo:hi], sq_pool)
        h = np.sqrt(np.clip(1.0 - bc, 0.0, None))
        return _mean_over_states(h, self.seen[lo:hi], self.unseen, self.n_s[lo:hi])

    def spread(self, lo: int, hi: int) -> float:
        """Mean distance of the cluster's atoms (those with data) from its pooled distribution."""
        if hi - lo < 2:
            return 0.0
        key = (lo, hi)
        if key not in self._spread:
            has = self.has_data[lo:hi]  # type: ignore[index]
            self._spread[key] = float(self.distances(lo, hi)[has].mean()) if has.any() else 0.0
        return self._spread[key]


# --------------------------------------------------------------------------------------------
# split and merge (thesis Sec. 3.1)
# --------------------------------------------------------------------------------------------

def _split(at: _Atoms, lo: int, hi: int, epsilon: float) -> list[tuple[int, int]]:
    """Split into two equal halves while the spread exceeds epsilon (recursive)."""
    if hi - lo < 2 or at.spread(lo, hi) <= epsilon:
        return [(lo, hi)]
    mid = lo + (hi - lo) // 2
    return _split(at, lo, mid, epsilon) + _split(at, mid, hi, epsilon)


def _merge(at: _Atoms, clusters: list[tuple[int, int]], delta: float) -> list[tuple[int, int]]:
    """Merge neighbours while the merged spread <= delta (iterative passes, Fig 3.3).

    In one pass each cluster i is merged with cluster i+1 when their union's spread is at
    most delta, and the pass goes on after the merged pair (pairs, as in Fig 3.3); passes
    repeat until one merges nothing.
    """
    cl = list(clusters)
    while True:
        out: list[tuple[int, int]] = []
        i, merged = 0, False
        while i < len(cl):
            if i + 1 < len(cl) and at.spread(cl[i][0], cl[i + 1][1]) <= delta:
                out.append((cl[i][0], cl[i + 1][1]))
                i += 2
                merged = True
            else:
                out.append(cl[i])
                i += 1
        cl = out
        if not merged:
            return cl


def split_merge(counts: np.ndarray, *, epsilon: float = EPSILON, delta: float = DELTA,
                max_rounds: int = 50, unseen: str = "drop",
                trace: list[dict[str, Any]] | None = None) -> list[tuple[int, int]]:
    """Split-and-merge clustering of the atoms (thesis Sec. 3.1; DESIGN.md "Sections").

    Starting from one cluster of all atoms, each round splits every cluster into two equal
    halves (the lower half takes the smaller one when the count is odd) while its spread
    -- the mean Eq 3.1 distance of its atoms from its pooled action distributions -- exceeds
    ``epsilon`` (recursively), then merges neighbours while the merged cluster's spread is at
    most ``delta`` (iteratively, :func:`_merge`).  Rounds repeat until the clusters do not
    change, a clustering seen before returns (a cycle), or ``max_rounds`` is reached.

    Returns the raw clusters as atom index ranges ``[(lo, hi), ...]`` tiling ``0..n_atoms``
    (the analogue of Table 3.1).  When ``trace`` is a list, one dict per round is appended:
    ``{"round", "n_after_split", "cuts_after_split", "cuts_after_merge", "stop"}``, cuts
    being the first atoms of the second and later clusters; ``stop`` is None until the last
    round, then "converged", "cycle" or "max_rounds".
    """
    _check_unseen(unseen)
    if not (epsilon > 0 and math.isfinite(epsilon)):
        raise InputError(f"epsilon: must be a positive number, got {epsilon}")
    if not (delta > 0 and math.isfinite(delta)):
        raise InputError(f"delta: must be a positive number, got {delta}")
    if max_rounds < 1:
        raise InputError(f"max_rounds: must be at least 1, got {max_rounds}")
    at = _Atoms(counts, unseen)
    clusters = [(0, at.n)]
    seen = {tuple(clusters)}
    for r in range(1, max_rounds + 1):
        split = [piece for lo, hi in clusters for piece in _split(at, lo, hi, epsilon)]
        merged = _merge(at, split, delta)
        stop = None
        if merged == clusters:
            stop = "converged"
        elif tuple(merged) in seen:
            stop = "cycle"
        elif r == max_rounds:
            stop = "max_rounds"
        if trace is not None:
            trace.append({"round": r, "n_after_split": len(split),
                          "cuts_after_split": [lo for lo, _ in split[1:]],
                          "cuts_after_merge": [lo for lo, _ in merged[1:]], "stop": stop})
        clusters = merged
        seen.add(tuple(clusters))
        if stop:
            break
    return clusters


def cluster_spreads(counts: np.ndarray, clusters: Sequence[tuple[int, int]], *,
                    unseen: str = "drop") -> list[float]:
    """Spread (mean Eq 3.1 distance of atoms from the pooled distribution) of each cluster."""
    at = _Atoms(counts, unseen)
    return [at.spread(lo, hi) for lo, hi in clusters]


def neighbour_distances(counts: np.ndarray, clusters: Sequence[tuple[int, int]], *,
                        unseen: str = "drop") -> list[float | None]:
    """Eq 3.1 distance between the pooled distributions of each cluster and the next one."""
    c = np.asarray(counts)
    out: list[float | None] = []
    for (lo, hi), (lo2, hi2) in zip(clusters[:-1], clusters[1:], strict=True):
        d = section_distance(c[lo:hi].sum(0), c[lo2:hi2].sum(0), unseen=unseen)
        out.append(None if math.isnan(d) else d)
    return out


def default_min_support(n_states: int, n_actions: int) -> int:
    """Default minimum support: one state-action pair per cell of a section's count table.

    A section with fewer pairs than ``S * A`` cells cannot populate even one action
    distribution per state on average, so its policy is mostly prior; the thesis merged such
    a "very sparse" section (0-67.5 ft) by hand.
    """
    return int(n_states * n_actions)


def adjust(clusters: Sequence[tuple[int, int]], counts: np.ndarray, *,
           min_length_ft: float = MIN_LENGTH_FT, min_support: int | None = None,
           atom: float = ATOM, into: str = "closest",
           unseen: str = "drop") -> list[tuple[int, int]]:
    """Merge tiny or sparse sections into a neighbour: the stated rule that replaces the
    thesis's hand edit of Table 3.1 into Table 3.2 (see ``ADJUST_RULE``).

    While more than one section violates ``length < min_length_ft`` or ``support <
    min_support`` (state-action pairs; default :func:`default_min_support`), the violating
    section with the smallest support (ties: the shorter, then the leftmost) is merged into a
    neighbour -- the only one at either end of the road, otherwise the one at the smaller
    Eq 3.1 distance (``into="closest"``; the previous one when the distance is undefined) or
    always the previous one (``into="previous"``).  Defaults: 50 ft is about one second of
    driving at 35 mph, shorter than any manoeuvre a task could stand for, and twice the
    25 ft tolerance within which the bounds are asked to be found; the thesis removed
    sections of 2.5, 7.5 and 10 ft and kept ones of 342 ft and more.
    """
    c = np.asarray(counts)
    n = c.shape[0]
    check_tiling(list(clusters), n)
    if into not in ("closest", "previous"):
        raise InputError(f"into: must be 'closest' or 'previous', got {into!r}")
    if not (min_length_ft >= 0 and math.isfinite(min_length_ft)):
        raise InputError(f"min_length_ft: must be a non-negative number, got {min_length_ft}")
    ms = default_min_support(c.shape[1], c.shape[2]) if min_support is None else int(min_support)
    if ms < 0:
        raise InputError(f"min_support: must be non-negative, got {min_support}")
    per_atom = c.reshape(n, -1).sum(1)
    cum = np.concatenate([[0], np.cumsum(per_atom)])
    cl = [tuple(map(int, x)) for x in clusters]
    while len(cl) > 1:
        sup = [int(cum[hi] - cum[lo]) for lo, hi in cl]
        length = [(hi - lo) * atom for lo, hi in cl]
        bad = [i for i in range(len(cl)) if length[i] < min_length_ft - 1e-9 or sup[i] < ms]
        if not bad:
            break
        i = min(bad, key=lambda k: (sup[k], length[k], k))
        if i == 0:
            j = 1
        elif i == len(cl) - 1 or into == "previous":
            j = i - 1
        else:
            here = c[cl[i][0]:cl[i][1]].sum(0)
            d_prev = section_distance(c[cl[i - 1][0]:cl[i - 1][1]].sum(0), here, unseen=unseen)
            d_next = section_distance(here, c[cl[i + 1][0]:cl[i + 1][1]].sum(0), unseen=unseen)
            j = i + 1 if (not math.isnan(d_next)) and (math.isnan(d_prev) or d_next < d_prev) else i - 1
        a, b = min(i, j), max(i, j)
        cl[a:b + 1] = [(cl[a][0], cl[b][1])]
    return [(int(lo), int(hi)) for lo, hi in cl]


def neighbour_test(y: Any, state: Any, action: Any, vehicle: Any, n_states: int,
                   n_actions: int, lo: int, mid: int, hi: int, *, n_draws: int = N_DRAWS,
                   seed: int = 0, road: tuple[float, float] = ROAD, atom: float = ATOM,
                   unseen: str = "drop", null: str = "scan",
                   min_length_ft: float = MIN_LENGTH_FT) -> tuple[float, float]:
    """Are sections ``[lo, mid)`` and ``[mid, hi)`` (atoms) told apart by their drivers?

    Test statistic: their Eq 3.1 distance (:func:`section_distance`).  Null hypothesis: one
    policy holds over ``[lo, hi)``, so splitting the road there separates the actions no
    more than splitting the same vehicles at random.  Vehicles are the units: a driver may
    hold an action over many 0.1 s frames, so a frame-level (multinomial) null is far too
    narrow for real data.  Returns ``(distance, p)`` with the permutation p-value
    ``p = (1 + #{null >= observed}) / (n_draws + 1)``.  The draws are seeded by ``(seed, lo,
    mid, hi)``, so a pair's p-value does not depend on which other pairs were tested first.

    ``null="scan"`` (the default; ``SCAN_RULE``): the cut at ``mid`` was *chosen* by
    split-merge where the data differ, so the null re-runs that choice.  Each draw shifts
    every vehicle's sequence of (state, action) pairs in ``[lo, hi)`` circularly along its
    own path by a random number of frames -- behaviour no longer depends on position, while
    each driver's habits (held actions), the states it visits and the frames per stretch of
    road stay as they are -- and takes the largest distance over every candidate cut that
    leaves both sides at least ``min_length_ft`` (at most ``SCAN_CUTS``, evenly spaced;
    ``mid`` always among them).  The observed distance at ``mid`` is compared with that
    maximum: valid whichever way the cut was chosen, calibrated when it was chosen where
    the distance is largest (the tests check the p-values' spread on single-policy data).
    It costs about twice the fixed test (docs/sections.md).

    ``null="fixed"`` (the test as it was first written): each draw deals every vehicle to
    pseudo-section a with probability ``q`` = a's share of the pairs (to b otherwise) and
    takes the distance between the two pseudo-sections -- meant for a cut chosen before
    looking at the data, too small a p-value for a chosen one.  Dealing whole vehicles was
    rejected for the scan: a short side then holds a few whole vehicles (few states, many
    frames each) where the data hold a few frames of every vehicle, so its distances are
    smaller than the data's and single-policy data gave p <= 0.05 at 30% of chosen cuts.

    What the fixed null is worth (``benchmarks/bench_sections.py``,
    ``neighbour_test_calibration``): on single-policy simulated data the p-values of 16
    fixed, arbitrary cuts were above 0.25 in 13 and 0.005, 0.05 and 0.065 in the others (the
    first two at 100 ft, near the road's entry, where the simulator's cars start).  A
    state-stratified permutation of frames (exact for a policy that draws an action every
    frame) was tried and rejected: on the same data it called 3 of those 16 cuts
    significant at 5%, as small departures from a memoryless policy are always significant
    with half a million frames.  Not corrected for the cut having been chosen, its p-values
    are too small for split-merge's cuts: on the tests' direct generator single-policy data
    kept 2-8 such cuts at p <= 0.05 (the reason for the scan null).
    """
    _check_unseen(unseen)
    if null not in TEST_NULLS:
        raise InputError(f"null: must be one of {list(TEST_NULLS)}, got {null!r}")
    at = atom_index(y, road=road, atom=atom)
    m = (at >= lo) & (at < hi)
    sa = (np.asarray(state)[m].astype(np.int64) * n_actions + np.asarray(action)[m])
    side_b = at[m] >= mid
    veh = np.unique(np.asarray(vehicle)[m], return_inverse=True)[1].ravel()
    size = n_states * n_actions
    shape = (n_states, n_actions)
    ca = np.bincount(sa[~side_b], minlength=size).reshape(shape)
    cb = np.bincount(sa[side_b], minlength=size).reshape(shape)
    d = section_distance(ca, cb, unseen=unseen)
    if math.isnan(d):  # no state seen on both sides (or no frames): nothing to test
        return d, 1.0
    if null == "scan":
        return d, _scan_p(np.asarray(y, dtype=np.float64)[m], at[m], sa, veh, n_states,
                          n_actions, lo, mid, hi, d, n_draws=n_draws, seed=seed, unseen=unseen,
                          min_atoms=max(1, math.ceil(min_length_ft / atom - 1e-9)))
    q = ca.sum() / (ca.sum() + cb.sum())
    rng = np.random.default_rng([seed, lo, mid, hi])
    n_veh = int(veh.max()) + 1
    exceed = 0
    for _ in range(n_draws):
        g = (rng.random(n_veh) < q)[veh]
        xa = np.bincount(sa[g], minlength=size).reshape(shape)
        xb = np.bincount(sa[~g], minlength=size).reshape(shape)
        dn = section_distance(xa, xb, unseen=unseen)
        exceed += bool(math.isnan(dn) or dn >= d)
    return d, (1 + exceed) / (n_draws + 1)


@_njit
def _shifted_counts(first: np.ndarray, length: np.ndarray, shift: np.ndarray,
                    piece: np.ndarray, cell: np.ndarray,
                    out: np.ndarray) -> None:  # pragma: no cover
    """``out[piece, cell]`` counts after shifting each vehicle's cells circularly by
    ``shift`` frames along its frames ``first[v] .. first[v] + length[v] - 1``."""
    out[:] = 0
    for v in range(first.size):
        f, n, k = first[v], length[v], shift[v]
        for j in range(n):
            src = j + k
            if src >= n:
                src -= n
            out[piece[f + j], cell[f + src]] += 1


@_njit
def _cut_distances(part: np.ndarray, n_actions: int, rule: int) -> np.ndarray:  # pragma: no cover
    """Eq 3.1 averaged over states (:func:`section_distance`) at each cut between pieces:
    cut j has pieces 0..j on its left and the rest on its right; ``part`` (pieces, S * A)
    counts.  ``rule``: 0 drop, 1 zero (mean over the S states of ``part``), 2 pairs."""
    P, C = part.shape
    S = C // n_actions
    total = np.zeros(C)
    for q in range(P):
        for c in range(C):
            total[c] += part[q, c]
    left = np.zeros(C)
    out = np.full(P - 1, np.nan)
    for j in range(P - 1):
        for c in range(C):
            left[c] += part[j, c]
        hs = 0.0
        ws = 0.0
        k = 0
        for s in range(S):
            nl = 0.0
            nr = 0.0
            for a in range(n_actions):
                nl += left[s * n_actions + a]
                nr += total[s * n_actions + a] - left[s * n_actions + a]
            if nl <= 0.0 or nr <= 0.0:
                continue
            bc = 0.0
            for a in range(n_actions):
                x = left[s * n_actions + a]
                bc += math.sqrt(x * (total[s * n_actions + a] - x))
            h = math.sqrt(max(1.0 - bc / math.sqrt(nl * nr), 0.0))
            w = min(nl, nr) if rule == 2 else 1.0
            hs += h * w
            ws += w
            k += 1
        if rule == 1:
            out[j] = hs / S
        elif ws > 0:
            out[j] = hs / ws
    return out


def _scan_p(y: np.ndarray, atoms: np.ndarray, cells: np.ndarray, veh: np.ndarray,
            n_states: int, n_actions: int, lo: int, mid: int, hi: int, d_obs: float, *,
            n_draws: int, seed: int, unseen: str, min_atoms: int) -> float:
    """The p-value of :func:`neighbour_test`'s ``null="scan"`` (see there) for the frames of
    atoms ``[lo, hi)``: their positions, atoms, state-action cells and vehicle indices."""
    cuts = np.arange(lo + min_atoms, hi - min_atoms + 1)
    if cuts.size > SCAN_CUTS:
        cuts = cuts[np.unique(np.linspace(0, cuts.size - 1, SCAN_CUTS).round().astype(np.int64))]
    cuts = np.union1d(cuts, [mid])
    # a piece of road between two candidate cuts is the smallest unit the scan needs
    piece = np.searchsorted(cuts, atoms, side="right")
    rng = np.random.default_rng([seed, lo, mid, hi, 1])  # not the fixed null's stream
    exceed = 0
    for part, scale in _shifted_draws(y, veh, cells, piece, cuts.size + 1, n_states, n_actions,
                                      n_draws, rng, unseen):
        null = _cut_distances(part, n_actions, _RULE_CODE[unseen]) * scale
        # the cut re-chosen where these data differ most
        exceed += bool(np.all(np.isnan(null)) or np.nanmax(null) >= d_obs)
    return (1 + exceed) / (n_draws + 1)


def _shifted_draws(y: np.ndarray, veh: np.ndarray, cells: np.ndarray, piece: np.ndarray,
                   n_pieces: int, n_states: int, n_actions: int, n_draws: int,
                   rng: np.random.Generator, unseen: str) -> Iterator[tuple[np.ndarray, float]]:
    """The vehicle-resampling null of the scan test and the change view: ``n_draws`` times,
    shift each vehicle's sequence of (state, action) cells circularly along its own path
    (its frames ordered by ``y``) by a random number of frames, and yield the counts
    ``(n_pieces, cells)`` per piece of road (``piece``: each frame's, 0..n_pieces-1) with the
    factor that turns a distance over the visited states into one over all S states
    (``unseen="zero"``'s mean runs over all S; 1 otherwise).

    Behaviour then no longer depends on position, while each driver's habits (an action
    held over many frames), the states it visits and the frames per piece of road stay as
    they are.  Cells are those of the visited states only, so a draw costs the frames.
    """
    states, s_loc = np.unique(cells // n_actions, return_inverse=True)
    n_cells = states.size * n_actions
    cell = s_loc.ravel() * n_actions + cells % n_actions
    scale = states.size / n_states if unseen == "zero" else 1.0
    order = np.lexsort((y, veh))
    vs, cell_s = veh[order], cell[order].astype(np.int64)
    piece_s = np.asarray(piece)[order].astype(np.int64)
    first = np.flatnonzero(np.concatenate([[True], vs[1:] != vs[:-1]]))
    length = np.diff(np.concatenate([first, [vs.size]]))
    part = np.zeros((n_pieces, n_cells), np.int64)
    for _ in range(n_draws):
        shift = (rng.random(length.size) * length).astype(np.int64)
        _shifted_counts(first, length, shift, piece_s, cell_s, part)
        yield part, scale


def merge_indistinct(clusters: Sequence[tuple[int, int]], y: Any, state: Any, action: Any,
                     vehicle: Any, n_states: int, n_actions: int, *, level: float = TEST_LEVEL,
                     n_draws: int = N_DRAWS, seed: int = 0, road: tuple[float, float] = ROAD,
                     atom: float = ATOM, unseen: str = "drop", null: str = "scan",
                     min_length_ft: float = MIN_LENGTH_FT
                     ) -> tuple[list[tuple[int, int]], list[float]]:
    """Merge neighbouring sections that the data cannot tell apart (the last adjustment step).

    While some pair of neighbours has a :func:`neighbour_test` p-value above ``level``,
    merge the pair with the largest p-value (ties: the smaller distance, then the leftmost)
    and test the new section against its neighbours.  ``level=0`` switches the step off.
    The default level is 0.01, not 0.05: a run tests several pairs in turn (each merge makes
    new ones), and with the scan null's p-values calibrated a per-pair 0.05 kept a cut
    inside one policy in 2 of 20 simulated runs (docs/sections.md); the true bounds' p-values
    were 0.005, the smallest that 200 draws give.
    ``null`` is the test's null (``"scan"``: the cut re-chosen on every null draw among the
    cuts leaving both sides at least ``min_length_ft``; ``"fixed"``: the cut taken as given).
    Returns the sections and, for each remaining inner bound, its p-value (NaN when the
    step is off).  Why: a 2.5 ft atom holds a few frames per state, so a section with one
    policy has a noise spread near delta = 0.32 and split-merge can leave a cut inside it;
    such a cut separates sections whose distance is no larger than vehicle-to-vehicle noise.
    """
    cl = [tuple(map(int, x)) for x in clusters]
    if not 0.0 <= level < 1.0:
        raise InputError(f"level: must be in [0, 1), got {level}")
    if n_draws < 1:
        raise InputError(f"n_draws: must be at least 1, got {n_draws}")
    if level == 0.0:
        return [(lo, hi) for lo, hi in cl], [math.nan] * (len(cl) - 1)
    cache: dict[tuple[int, int, int], tuple[float, float]] = {}

    def test(i: int) -> tuple[float, float]:
        key = (cl[i][0], cl[i][1], cl[i + 1][1])
        if key not in cache:
            cache[key] = neighbour_test(y, state, action, vehicle, n_states, n_actions, *key,
                                        n_draws=n_draws, seed=seed, road=road, atom=atom,
                                        unseen=unseen, null=null, min_length_ft=min_length_ft)
        return cache[key]

    while len(cl) > 1:
        res = [test(i) for i in range(len(cl) - 1)]
        i = max(range(len(res)), key=lambda k: (res[k][1], -_nan_to(res[k][0], -1.0), -k))
        if res[i][1] <= level:
            break
        cl[i:i + 2] = [(cl[i][0], cl[i + 1][1])]
    return [(lo, hi) for lo, hi in cl], [test(i)[1] for i in range(len(cl) - 1)]


def _nan_to(x: float, v: float) -> float:
    return v if math.isnan(x) else x


# --------------------------------------------------------------------------------------------
# optimal segmentation by dynamic programming (no hand-set threshold)
# --------------------------------------------------------------------------------------------

@_njit
def _heldout_scores(cptr: np.ndarray, cidx: np.ndarray, cval: np.ndarray, sptr: np.ndarray,
                    sidx: np.ndarray, sval: np.ndarray, n_cells: int, n_states: int,
                    log_cell: np.ndarray, log_state: np.ndarray,
                    min_atoms: int) -> np.ndarray:  # pragma: no cover
    """Held-out score of every segment ``[i, j)``: sum over folds f of
    ``sum_sa m_f[s,a] log((t_f[s,a] + alpha) / (t_f[s] + A alpha))`` with ``m_f`` the fold's
    counts and ``t_f`` the counts of the other folds, both over atoms i..j-1.

    Atom j's non-empty cells (s * A + a) are ``cidx[cptr[j]:cptr[j+1]]`` with per-fold counts
    in the rows of ``cval`` (nnz, F); its non-empty states likewise in ``sidx``/``sval``.
    Terms are updated incrementally as j grows, touching only the cells of atom j, with logs
    looked up (``log_cell[x] = log(x + alpha)``, ``log_state[x] = log(x + A alpha)``).
    """
    n = cptr.size - 1
    F = cval.shape[1]
    out = np.full((n, n + 1), -np.inf)
    m = np.zeros((n_cells, F), np.int64)
    tot = np.zeros(n_cells, np.int64)
    ms = np.zeros((n_states, F), np.int64)
    tots = np.zeros(n_states, np.int64)
    for i in range(n):
        m[:] = 0
        tot[:] = 0
        ms[:] = 0
        tots[:] = 0
        score = 0.0
        for j in range(i, n):
            for p in range(cptr[j], cptr[j + 1]):
                c = cidx[p]
                t_old = tot[c]
                t_new = t_old
                for f in range(F):
                    t_new += cval[p, f]
                for f in range(F):
                    mo = m[c, f]
                    mn = mo + cval[p, f]
                    if mn > 0:
                        score += mn * log_cell[t_new - mn]
                        if mo > 0:
                            score -= mo * log_cell[t_old - mo]
                        m[c, f] = mn
                tot[c] = t_new
            for p in range(sptr[j], sptr[j + 1]):
                s = sidx[p]
                t_old = tots[s]
                t_new = t_old
                for f in range(F):
                    t_new += sval[p, f]
                for f in range(F):
                    mo = ms[s, f]
                    mn = mo + sval[p, f]
                    if mn > 0:
                        score -= mn * log_state[t_new - mn]
                        if mo > 0:
                            score += mo * log_state[t_old - mo]
                        ms[s, f] = mn
                tots[s] = t_new
            if j + 1 - i >= min_atoms:
                out[i, j + 1] = score
    return out


@_njit
def _bic_scores(counts: np.ndarray, cptr: np.ndarray, cidx: np.ndarray, sptr: np.ndarray,
                sidx: np.ndarray, n_actions: int, xlogx: np.ndarray, penalty: float,
                min_atoms: int) -> np.ndarray:  # pragma: no cover
    """Penalised in-sample score of every segment ``[i, j)``: the multinomial log-likelihood
    at the MLE, ``sum_sa n log n - sum_s n_s log n_s``, minus ``penalty`` per state seen in
    the segment (its ``A - 1`` free parameters times ``log(N) / 2``).  ``xlogx[x] = x log x``.
    """
    n, C = counts.shape
    S = C // n_actions
    out = np.full((n, n + 1), -np.inf)
    tot = np.zeros(C, np.int64)
    tots = np.zeros(S, np.int64)
    for i in range(n):
        tot[:] = 0
        tots[:] = 0
        score = 0.0
        for j in range(i, n):
            for p in range(cptr[j], cptr[j + 1]):
                c = cidx[p]
                score -= xlogx[tot[c]]
                tot[c] += counts[j, c]
                score += xlogx[tot[c]]
            for p in range(sptr[j], sptr[j + 1]):
                s = sidx[p]
                old = tots[s]
                add = 0
                for a in range(n_actions):
                    add += counts[j, s * n_actions + a]
                if old == 0:
                    score -= penalty
                score += xlogx[old] - xlogx[old + add]
                tots[s] = old + add
            if j + 1 - i >= min_atoms:
                out[i, j + 1] = score
    return out


def _csr(nonzero: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row pointers and column indices of the True entries of a 2-d boolean array."""
    rows, cols = np.nonzero(nonzero)
    ptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=nonzero.shape[0]))])
    return ptr.astype(np.int64), cols.astype(np.int64)


def _dp(score: np.ndarray, max_k: int) -> tuple[dict[int, float], dict[int, list[tuple[int, int]]]]:
    """Best total score and segmentation for each K = 1..max_k: O(K n^2) over ``score[i, j]``."""
    n = score.shape[0]
    best = np.full((max_k + 1, n + 1), -np.inf)
    arg = np.zeros((max_k + 1, n + 1), np.int64)
    best[1] = score[0]
    totals: dict[int, float] = {}
    cuts: dict[int, list[tuple[int, int]]] = {}
    for k in range(1, max_k + 1):
        if k > 1:
            cand = best[k - 1, :n, None] + score
            arg[k] = np.argmax(cand, axis=0)
            best[k] = cand[arg[k], np.arange(n + 1)]
        if not np.isfinite(best[k, n]):
            continue
        segs, j = [], n
        for kk in range(k, 0, -1):
            i = int(arg[kk, j]) if kk > 1 else 0
            segs.append((i, j))
            j = i
        totals[k] = float(best[k, n])
        cuts[k] = segs[::-1]
    return totals, cuts


def random_folds(counts: np.ndarray, n_folds: int = 5, *, seed: int = 0) -> np.ndarray:
    """Split counts into ``n_folds`` by assigning every state-action pair to a fold uniformly.

    Exact binomial thinning (fold f takes Binomial(rest, 1 / (n_folds - f)) of what is left);
    a fallback for :func:`segment` when no per-vehicle folds are given.  Pairs of one vehicle
    are correlated, so :func:`fold_counts` (folds of whole vehicles) is the honest choice.
    """
    rng = np.random.default_rng(seed)
    rest = np.asarray(counts, dtype=np.int64).copy()
    out = np.zeros((n_folds,) + rest.shape, np.int64)
    for f in range(n_folds - 1):
        out[f] = rng.binomial(rest, 1.0 / (n_folds - f))
        rest -= out[f]
    out[-1] = rest
    return out


def fold_counts(y: Any, state: Any, action: Any, group: Any, n_states: int, n_actions: int, *,
                n_folds: int = 5, seed: int = 0, road: tuple[float, float] = ROAD,
                atom: float = ATOM) -> np.ndarray:
    """Per-fold atom counts ``(n_folds, n_atoms, S, A)``, folds of whole groups (vehicles).

    Groups are shuffled with ``seed`` and dealt round-robin into folds, so fold sizes differ
    by at most one group.
    """
    if n_folds < 2:
        raise InputError(f"n_folds: must be at least 2, got {n_folds}")
    g = pd.factorize(np.asarray(group))[0]
    n_groups = int(g.max()) + 1 if g.size else 0
    if n_groups < n_folds:
        raise InputError(f"n_folds: {n_folds} folds need at least as many vehicles, got {n_groups}")
    perm = np.random.default_rng(seed).permutation(n_groups)
    fold_of_group = np.empty(n_groups, np.int64)
    fold_of_group[perm] = np.arange(n_groups) % n_folds
    f = fold_of_group[g]
    y = np.asarray(y, dtype=np.float64)
    s = np.asarray(state)
    a = np.asarray(action)
    return np.stack([atom_counts(y[f == k], s[f == k], a[f == k], n_states, n_actions,
                                 road=road, atom=atom) for k in range(n_folds)])


def loglik(counts: np.ndarray, clusters: Sequence[tuple[int, int]], *, alpha: float = 0.0) -> float:
    """In-sample log-likelihood of the actions given the states, one policy per cluster.

    Each cluster's policy is its smoothed MLE ``(n_sa + alpha) / (n_s + A alpha)``.
    """
    c = np.asarray(counts, dtype=np.float64)
    total = 0.0
    for lo, hi in clusters:
        n = c[lo:hi].sum(0)
        ns = n.sum(-1, keepdims=True)
        p = np.divide(n + alpha, ns + n.shape[-1] * alpha, out=np.ones_like(n), where=(n + alpha) > 0)
        total += float(np.sum(np.where(n > 0, n * np.log(p), 0.0)))
    return total


@dataclass
class Segmentation:
    """Result of :func:`segment`; atom index ranges in ``cuts_by_k``, feet in ``bounds_by_k``.

    ``scores[k]`` is the criterion of the best k-section segmentation (held-out
    log-likelihood in nats summed over folds, or the BIC-penalised log-likelihood);
    ``loglik[k]`` its in-sample log-likelihood at the sections' MLE; ``best_k`` the number
    of sections with the best score (the smallest such k on a tie) and ``k`` the number
    taken (``rule``: ``"1se"``, the smallest k within one standard error of ``best_k``, or
    ``"best"``).  Held-out only: ``fold_scores[k]`` the score of each fold, ``se[k]`` the
    standard error of ``scores[k] - scores[best_k]`` (paired by fold; 0 for ``best_k``).
    """

    k: int
    criterion: str
    scores: dict[int, float]
    loglik: dict[int, float]
    cuts_by_k: dict[int, list[tuple[int, int]]]
    bounds_by_k: dict[int, list[list[float]]]
    config: dict[str, Any] = field(default_factory=dict)
    best_k: int = 0
    rule: str = "best"
    se: dict[int, float] = field(default_factory=dict)
    fold_scores: dict[int, list[float]] = field(default_factory=dict)

    @property
    def cuts(self) -> list[tuple[int, int]]:
        return self.cuts_by_k[self.k]

    @property
    def bounds(self) -> list[list[float]]:
        return self.bounds_by_k[self.k]


def fold_scores(folds: np.ndarray, clusters: Sequence[tuple[int, int]], *,
                alpha: float = 0.5) -> np.ndarray:
    """Held-out score of each fold (F,) for one segmentation: fold f's actions scored by
    each section's policy ``(t_sa + alpha) / (t_s + A alpha)`` from the other folds' counts
    ``t``.  Their sum is :func:`segment`'s held-out score of ``clusters``."""
    fo = np.asarray(folds, dtype=np.float64)
    A = fo.shape[-1]
    out = np.zeros(fo.shape[0])
    for lo, hi in clusters:
        m = fo[:, lo:hi].sum(1)  # (F, S, A)
        t = m.sum(0)[None] - m
        ms, ts = m.sum(-1), t.sum(-1)
        out += np.where(m > 0, m * np.log(t + alpha), 0.0).sum((1, 2))
        out -= np.where(ms > 0, ms * np.log(ts + A * alpha), 0.0).sum(1)
    return out


def one_se_k(scores: dict[int, float], folds_by_k: dict[int, Any]) -> tuple[int, int, dict[int, float]]:
    """The one-standard-error rule over held-out fold scores: ``(k, best_k, se)``.

    ``best_k`` has the largest total score (the smallest k on a tie); ``se[k]`` is the
    standard error of ``scores[k] - scores[best_k]``: ``sqrt(F)`` times the standard
    deviation (ddof 1) over the F folds of the per-fold differences (``K_RULE_TEXT``).
    Paired by fold because fold totals differ by the folds' sizes far more than K changes
    them.  ``k`` is the smallest k with ``scores[k] >= scores[best_k] - se[k]``.
    """
    best = min(scores, key=lambda k: (-round(scores[k], 9), k))
    ref = np.asarray(folds_by_k[best], dtype=np.float64)
    se: dict[int, float] = {}
    for k in scores:
        diff = np.asarray(folds_by_k[k], dtype=np.float64) - ref
        se[k] = float(math.sqrt(diff.size) * diff.std(ddof=1)) if diff.size > 1 else 0.0
    k = min(kk for kk in scores if scores[kk] >= scores[best] - se[kk] - 1e-9)
    return k, best, se


def segment(counts: np.ndarray, *, max_sections: int = 8, criterion: str = "heldout",
            folds: np.ndarray | None = None, n_folds: int = 5, alpha: float = 0.5,
            min_atoms: int = 1, seed: int = 0, road: tuple[float, float] = ROAD,
            atom: float = ATOM, rule: str = "1se") -> Segmentation:
    """Optimal contiguous segmentation of the atoms for every K = 1..max_sections.

    Each section has its own policy (a multinomial action distribution per state).  The
    score of a segmentation is a sum over its sections, so dynamic programming finds the
    best one for every K exactly in O(K n^2) over a table of all n(n+1)/2 segment scores,
    which a numba kernel fills incrementally from each atom's non-empty cells:

    * ``criterion="heldout"`` (default): the held-out log-likelihood summed over folds --
      each fold's actions scored by the section's policy estimated from the other folds,
      ``(n_sa + alpha) / (n_s + A alpha)`` -- so a section boundary pays for itself only if
      it predicts unseen drivers better.  ``folds`` (F, n_atoms, S, A) should hold folds of
      whole vehicles (:func:`fold_counts`); without it pairs are dealt into ``n_folds``
      random folds (:func:`random_folds`, seeded).
    * ``criterion="bic"``: the in-sample log-likelihood at the MLE minus
      ``(A - 1) log(N) / 2`` for each state seen in each section.  Frames of one vehicle are
      correlated, so BIC tends to keep spurious sections on long trajectories; prefer
      ``heldout``.

    The number of sections (held-out): ``rule="1se"`` (default) takes the smallest K whose
    score is within one standard error of the best K's (:func:`one_se_k`: a K that beats a
    smaller one by less than the folds disagree is noise), ``rule="best"`` the best K.
    BIC takes the best K.  ``scores`` reports every K.  ``min_atoms`` is the shortest
    section allowed (1 = no constraint; the stage's default is 50 ft).
    """
    if rule not in K_RULES:
        raise InputError(f"rule: must be one of {list(K_RULES)}, got {rule!r}")
    if criterion not in CRITERIA:
        raise InputError(f"criterion: must be one of {list(CRITERIA)}, got {criterion!r}")
    if max_sections < 1:
        raise InputError(f"max_sections: must be at least 1, got {max_sections}")
    if not (alpha > 0 and math.isfinite(alpha)):
        raise InputError(f"alpha: must be a positive number, got {alpha}")
    if min_atoms < 1:
        raise InputError(f"min_atoms: must be at least 1, got {min_atoms}")
    c = np.asarray(counts)
    if c.ndim != 3:
        raise ValueError(f"counts must be (n_atoms, S, A), got shape {c.shape}")
    c = c.astype(np.int64)
    n, S, A = c.shape
    if n != n_atoms_of(road, atom):
        raise ValueError(f"counts has {n} atoms, the road {list(road)} at {atom} ft has "
                         f"{n_atoms_of(road, atom)}")
    flat = c.reshape(n, S * A)
    cptr, cidx = _csr(flat > 0)
    sptr, sidx = _csr(c.sum(-1) > 0)
    total = int(flat.sum())
    max_k = min(max_sections, n // min_atoms)
    if criterion == "heldout":
        if folds is None:
            folds = random_folds(c, n_folds, seed=seed)
        fo = np.asarray(folds).astype(np.int64)
        if fo.ndim != 4 or fo.shape[1:] != c.shape or not np.array_equal(fo.sum(0), c):
            raise ValueError("folds must be (F, n_atoms, S, A) and sum to counts")
        log_cell = np.log(np.arange(total + 1) + alpha)
        log_state = np.log(np.arange(total + 1) + A * alpha)
        fc = fo.reshape(fo.shape[0], n * S * A)
        fs = fo.sum(-1).reshape(fo.shape[0], n * S)
        cval = np.ascontiguousarray(fc[:, (flat > 0).ravel()].T)
        sval = np.ascontiguousarray(fs[:, (c.sum(-1) > 0).ravel()].T)
        score = _heldout_scores(cptr, cidx, cval, sptr, sidx, sval, S * A, S, log_cell,
                                log_state, int(min_atoms))
        n_f = int(fo.shape[0])
    else:
        x = np.arange(total + 1, dtype=np.float64)
        xlogx = x * np.log(np.where(x > 0, x, 1.0))
        penalty = 0.5 * (A - 1) * math.log(max(total, 2))
        score = _bic_scores(flat, cptr, cidx, sptr, sidx, A, xlogx, penalty, int(min_atoms))
        n_f = 0
    totals, cuts = _dp(score, max_k)
    k_best = min(totals, key=lambda k: (-round(totals[k], 9), k))
    k_taken, used = k_best, "best"
    se: dict[int, float] = {}
    per_fold: dict[int, list[float]] = {}
    if criterion == "heldout":
        per_fold = {k: fold_scores(fo, cl, alpha=alpha).tolist() for k, cl in cuts.items()}
        k_1se, _, se = one_se_k(totals, per_fold)
        if rule == "1se":
            k_taken, used = k_1se, "1se"
    return Segmentation(
        k=k_taken, criterion=criterion, scores=totals,
        loglik={k: loglik(c, cl) for k, cl in cuts.items()},
        cuts_by_k=cuts, bounds_by_k={k: atoms_to_ft(cl, road=road, atom=atom) for k, cl in cuts.items()},
        config={"criterion": criterion, "max_sections": max_sections, "alpha": alpha,
                "n_folds": n_f, "min_atoms": min_atoms, "seed": seed, "n_pairs": total,
                "rule": used},
        best_k=k_best, rule=used, se=se, fold_scores=per_fold)


# --------------------------------------------------------------------------------------------
# road profile (Fig 3.4)
# --------------------------------------------------------------------------------------------

def _bins(road: tuple[float, float], bin_ft: float) -> np.ndarray:
    """Bin edges ``road[0] + k bin_ft``, the last one cut at ``road[1]``."""
    lo, hi = float(road[0]), float(road[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise InputError(f"road: must be two finite numbers lo < hi, got {list(road)}")
    if not (math.isfinite(bin_ft) and bin_ft > 0):
        raise InputError(f"bin_ft: must be a positive length in ft, got {bin_ft}")
    n = int(math.ceil((hi - lo) / bin_ft - 1e-9))
    return np.minimum(lo + bin_ft * np.arange(n + 1), hi)


def road_profile(y: Any, vel: Any, accel: Any, *, road: tuple[float, float] = ROAD,
                 bin_ft: float = 10.0) -> pd.DataFrame:
    """Mean velocity and mean acceleration of car-A frames per position bin (Fig 3.4).

    Bins are ``[road[0] + k bin_ft, road[0] + (k + 1) bin_ft)``, the last one cut at
    ``road[1]``.  Columns: ``y`` (bin centre, ft), ``vel`` (ft/s), ``accel`` (ft/s^2), both
    NaN in a bin without frames, and ``frames`` (frames in the bin).  NaN values are left
    out of their column's mean.
    """
    edges = _bins(road, bin_ft)
    lo, hi, n = edges[0], edges[-1], edges.size - 1
    y = np.asarray(y, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        keep = (y >= lo) & (y < hi)
    k = np.minimum(((y[keep] - lo) // bin_ft).astype(np.int64), n - 1)
    out = {"y": (edges[:-1] + edges[1:]) / 2}
    for name, v in (("vel", vel), ("accel", accel)):
        x = np.asarray(v, dtype=np.float64)[keep]
        ok = ~np.isnan(x)
        num = np.bincount(k[ok], weights=x[ok], minlength=n)
        den = np.bincount(k[ok], minlength=n)
        out[name] = np.divide(num, den, out=np.full(n, np.nan), where=den > 0)
    out["frames"] = np.bincount(k, minlength=n).astype(np.int64)
    return pd.DataFrame(out)


# --------------------------------------------------------------------------------------------
# the change view: where does behaviour change, independently of any section finder
# --------------------------------------------------------------------------------------------

def change_view(y: Any, state: Any, action: Any, vehicle: Any, n_states: int, n_actions: int,
                *, road: tuple[float, float] = ROAD, bin_ft: float = CHANGE_BIN_FT,
                n_boot: int = CHANGE_N_BOOT, seed: int = 0, level: float = CHANGE_LEVEL,
                unseen: str = "pairs") -> dict[str, np.ndarray]:
    """Where behaviour changes along the road, seen without any section finder.

    The road is cut into bins of ``bin_ft`` (the last one cut at ``road[1]``).  For each bin,
    ``distance`` is the Eq 3.1 distance averaged over states (:func:`section_distance`) of
    its per-state action distribution from that of its neighbours pooled (the bins either
    side; one at the ends of the road), with ``unseen="pairs"`` (each shared state weighted
    by the smaller of its two counts: a 50 ft bin sees many states a few times, and the
    unweighted mean is mostly their noise).  ``band`` is the ``level`` quantile of the same
    distance under vehicle resampling within the pooled pair (the bin and its neighbours):
    each of ``n_boot`` draws shifts every vehicle's (state, action) sequence there
    circularly along its own path (the scan null of :func:`neighbour_test`), so behaviour
    no longer depends on position while each driver's habits and the frames per bin stay.
    A distance above its band is a change that vehicle-to-vehicle noise does not explain
    (with 24 bins and ``level`` 0.95, about one bin in a profile without any change).
    Draws are seeded by ``(seed, bin)``.

    Returns arrays over bins: ``y`` (centre, ft), ``lo``, ``hi``, ``distance``, ``band``
    (NaN where a bin or its neighbours have no state in common) and ``pairs`` (state-action
    pairs in the bin).
    """
    _check_unseen(unseen)
    if n_boot < 1:
        raise InputError(f"n_boot: must be at least 1, got {n_boot}")
    if not 0.0 < level < 1.0:
        raise InputError(f"level: must be in (0, 1), got {level}")
    edges = _bins(road, bin_ft)
    nb = edges.size - 1
    y = np.asarray(y, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        keep = (y >= edges[0]) & (y < edges[-1])
    y_in = y[keep]
    k = np.minimum(((y_in - edges[0]) // bin_ft).astype(np.int64), nb - 1)
    sa = np.asarray(state)[keep].astype(np.int64) * n_actions + np.asarray(action)[keep]
    veh = pd.factorize(np.asarray(vehicle)[keep])[0]
    size = n_states * n_actions
    dist = np.full(nb, np.nan)
    band = np.full(nb, np.nan)
    for b in range(nb):
        win = (k >= b - 1) & (k <= b + 1)
        here = k[win] == b
        if not here.any() or here.all():
            continue
        c_here = np.bincount(sa[win][here], minlength=size)
        c_nbr = np.bincount(sa[win][~here], minlength=size)
        d = section_distance(c_here.reshape(n_states, n_actions),
                             c_nbr.reshape(n_states, n_actions), unseen=unseen)
        if math.isnan(d):
            continue
        dist[b] = d
        rng = np.random.default_rng([seed, b])
        null = np.array([
            _cut_distances(part, n_actions, _RULE_CODE[unseen])[0] * scale
            for part, scale in _shifted_draws(y_in[win], veh[win], sa[win], here, 2, n_states,
                                              n_actions, n_boot, rng, unseen)])
        null = null[~np.isnan(null)]
        if null.size:
            band[b] = float(np.quantile(null, level))
    return {"y": (edges[:-1] + edges[1:]) / 2, "lo": edges[:-1], "hi": edges[1:],
            "distance": dist, "band": band,
            "pairs": np.bincount(k, minlength=nb).astype(np.int64)}


# --------------------------------------------------------------------------------------------
# the run-folder stage
# --------------------------------------------------------------------------------------------

INTO_RULES = ("closest", "previous")


@dataclass(frozen=True)
class SectionsOptions(Options):
    """``[sections]``: how the task sections are found (thesis Ch. 3) -- the method, the
    split-merge thresholds and adjustment rule, the segmentation's criterion and folds."""

    TABLE = "sections"

    method: str = option("splitmerge", choices=METHODS,
                         help="thesis split-merge clustering or optimal segmentation")
    atom: float = option(ATOM, gt=0, cli=False,
                         help="length of an atomic section in ft (must tile the road window)")
    epsilon: float = option(EPSILON, gt=0, help="split-merge: split threshold")
    delta: float = option(DELTA, gt=0, help="split-merge: merge threshold")
    min_length_ft: float = option(MIN_LENGTH_FT, ge=0, flag="--min-length", metavar="FT",
                                  help="split-merge adjustment: shortest section in ft")
    min_support: int | None = option(None, ge=0, metavar="N",
                                     help="split-merge adjustment: fewest state-action pairs; "
                                          "unset means n_states * n_actions")
    test_level: float = option(TEST_LEVEL, ge=0, lt=1, metavar="P",
                               help="split-merge adjustment: merge neighbours whose "
                                    "vehicle-resampling test p-value is above P (0: off)")
    n_draws: int = option(N_DRAWS, ge=1, flag="--draws", metavar="B",
                          help="split-merge adjustment: null draws per test")
    test_null: str = option("scan", choices=TEST_NULLS,
                            help="split-merge adjustment: the test's null re-chooses the cut "
                                 "on every draw (scan) or takes it as given (fixed)")
    into: str = option("closest", choices=INTO_RULES, cli=False,
                       help="split-merge adjustment: merge a violating section into the "
                            "closer neighbour or always the previous one")
    unseen: str = option("drop", choices=UNSEEN_RULES,
                         help="split-merge: how Eq 3.1 treats states unseen on one side")
    max_rounds: int = option(50, ge=1, cli=False, help="split-merge: most split-merge rounds")
    max_sections: int = option(8, ge=1, metavar="K",
                               help="segment: largest number of sections tried")
    criterion: str = option("heldout", choices=CRITERIA,
                            help="segment: how the number of sections is chosen")
    n_folds: int = option(5, ge=2, flag="--folds",
                          help="segment: vehicle folds for the held-out score")
    alpha: float = option(0.5, gt=0, cli=False,
                          help="segment: Dirichlet pseudo-count of the held-out score")
    segment_min_length_ft: float = option(MIN_LENGTH_FT, ge=0, flag="--segment-min-length",
                                          metavar="FT",
                                          help="segment: shortest section allowed in ft "
                                               "(0: no constraint)")
    k_rule: str = option("1se", choices=K_RULES,
                         help="segment: the smallest K within one fold standard error of the "
                              "best held-out score (1se) or the best K")
    bin_ft: float = option(10.0, gt=0, cli=False, help="bin width in ft of the road profile")
    change_bin_ft: float = option(CHANGE_BIN_FT, gt=0, cli=False,
                                  help="bin width in ft of the change view")
    change_draws: int = option(CHANGE_N_BOOT, ge=0, cli=False,
                               help="vehicle-resampling draws per bin of the change view "
                                    "(0: no change view)")
    seed: int = option(0, ge=0, help="seed of the fold assignment and the neighbour test")

    def check(self) -> None:
        try:
            n_atoms_of(ROAD, self.atom)
        except InputError as exc:
            raise OptionError("atom", str(exc).split(": ", 1)[-1]) from None


def _support(counts: np.ndarray, clusters: Sequence[tuple[int, int]]) -> list[int]:
    per_atom = counts.reshape(counts.shape[0], -1).sum(1)
    return [int(per_atom[lo:hi].sum()) for lo, hi in clusters]


@provenance.stage("sections", SectionsOptions)
def sections_run(run: Path | str, *, options: SectionsOptions | None = None,
                 road: tuple[float, float] | None = None, progress: bool = False,
                 **overrides: Any) -> dict[str, Any]:
    """Find the task sections of a run folder and write ``sections.json`` (atomically).

    The settings are ``options`` (default :class:`SectionsOptions`'s) with ``overrides``
    (its field names) replacing them; a bad value raises InputError naming the option.
    Reads ``trajectories.parquet`` (y, state, action, vehicle, vel, accel) and the state
    space of ``mdp.json``.  ``method="splitmerge"``: :func:`split_merge`, then :func:`adjust`
    and :func:`merge_indistinct` at ``test_level`` (0: off) with ``n_draws`` null draws
    (``raw_bounds`` = Table 3.1 analogue, ``bounds`` = Table 3.2 analogue).
    ``method="segment"``: :func:`segment` with folds of whole vehicles (seeded); ``bounds``
    = ``raw_bounds`` = the best K, and ``bounds_by_k`` holds the best bounds for every K;
    ``segment_min_length_ft`` (default 50 ft) is the shortest section it may use and
    ``k_rule`` how K is taken.  ``road`` (default: the window the run was extracted with,
    :func:`mergeirl.runfolder.load_road`; the thesis's 0-1200 ft) is the stretch the
    sections tile.  Returns the dict written: ``method``, ``bounds``, ``raw_bounds`` (ft,
    tiling ``road``), ``support``/``raw_support`` (state-action pairs per section),
    ``scores``, ``road_profile`` (Fig 3.4 data), ``change_view`` (:func:`change_view`; null
    with ``change_draws`` 0), ``config`` and, for ``segment``, ``bounds_by_k``,
    ``loglik_by_k``, ``se_by_k``, ``fold_scores_by_k`` (keys "1", "2", ...) and ``best_k``.
    """
    from tqdm import tqdm

    from mergeirl.io import write_json
    from mergeirl.runfolder import (
        SECTIONS_JSON,
        TRAJECTORIES,
        load_mdp,
        load_road,
        load_trajectories,
    )

    opts = SectionsOptions.make(overrides, label=str, base=options or SectionsOptions())
    run = Path(run)
    road = load_road(run) if road is None else (float(road[0]), float(road[1]))
    n_atoms_of(road, opts.atom)
    traj = load_trajectories(run)
    ss = load_mdp(run).statespace
    S, A = ss.n_states, ss.n_actions
    y = traj["y"].to_numpy(np.float64)
    state = traj["state"].to_numpy()
    action = traj["action"].to_numpy()
    try:
        counts = atom_counts(y, state, action, S, A, road=road, atom=opts.atom)
    except ValueError as exc:
        raise InputError(f"{run / TRAJECTORIES}: {exc}") from None
    if counts.sum() == 0:
        raise InputError(f"{run / TRAJECTORIES}: no car-A frames inside the road window "
                         f"{list(road)} ft")
    with tqdm(total=3, desc="sections", unit="step", disable=not progress) as bar:
        out, config = _find_sections(counts, traj, opts, road)
        bar.update()
        prof = road_profile(y, traj["vel"].to_numpy(np.float64),
                            traj["accel"].to_numpy(np.float64), road=road, bin_ft=opts.bin_ft)
        bar.update()
        view = None
        if opts.change_draws > 0:
            view = change_view(y, state, action, traj["vehicle"].to_numpy(), S, A, road=road,
                               bin_ft=opts.change_bin_ft, n_boot=opts.change_draws,
                               seed=opts.seed, unseen=opts.unseen)
        bar.update()
    out["road_profile"] = {c: _nulls(prof[c].tolist()) for c in ("y", "vel", "accel", "frames")}
    out["change_view"] = None if view is None else {
        "y": view["y"].tolist(), "distance": _nulls(view["distance"].tolist()),
        "band": _nulls(view["band"].tolist()), "pairs": view["pairs"].tolist(),
        "bin_ft": opts.change_bin_ft, "level": CHANGE_LEVEL, "n_boot": opts.change_draws,
        "seed": opts.seed}
    config["road_profile_bin_ft"] = opts.bin_ft
    config["change_view"] = {"bin_ft": opts.change_bin_ft, "n_boot": opts.change_draws,
                             "level": CHANGE_LEVEL}
    out["config"] = config
    write_json(run / SECTIONS_JSON, out)
    return out


def _nulls(values: list[Any]) -> list[Any]:
    """NaN -> None (JSON has no NaN)."""
    return [None if (isinstance(v, float) and math.isnan(v)) else v for v in values]


def recorded_options(config: dict[str, Any]) -> SectionsOptions:
    """The :class:`SectionsOptions` that a ``sections.json``'s ``config`` table records.

    Keys of that table that are not options (counts, the rule texts) are ignored; what the
    file does not record takes the record's default, except the neighbour test, which files
    written before it existed did not run (``test_level`` 0).  The split-merge adjustment's
    settings are read from its ``adjust`` sub-table; a segmentation's ``min_length_ft`` is
    its ``segment_min_length_ft``.  Files written before the one-standard-error rule, the
    50 ft default minimum and the scan null took the best K, no minimum and the fixed null.
    """
    method = config.get("method")
    if method not in METHODS:
        raise InputError(f"sections config: unknown method {method!r}")
    known = {f.name for f in fields(SectionsOptions)}
    values = {k: v for k, v in config.items()
              if k in known and v is not None and not isinstance(v, dict | list)}
    if method == "segment":
        values["segment_min_length_ft"] = values.pop("min_length_ft", 0.0)
        values.setdefault("k_rule", "best")
    else:
        values.pop("min_length_ft", None)
        adj = config.get("adjust") or {}
        values.update({k: adj[k] for k in ("min_length_ft", "min_support", "into")
                       if adj.get(k) is not None})
        test = adj.get("test") or {}  # files written before the test existed: no test
        values["test_level"] = test.get("level", 0.0)
        if test.get("n_draws") is not None:
            values["n_draws"] = test["n_draws"]
        values["test_null"] = test.get("null", "fixed")
    return SectionsOptions.make(values, label=lambda name: f"sections config: {name}")


def find_bounds(traj: pd.DataFrame, n_states: int, n_actions: int,
                config: dict[str, Any]) -> np.ndarray:
    """Section bounds (K, 2) of ``traj`` found with the settings a ``sections.json`` records.

    ``config`` is that file's ``config`` table (as written by :func:`sections_run`, read by
    :func:`recorded_options`); the same method, thresholds, adjustment rule, folds and seed
    are applied to other frames, e.g. the training vehicles of a held-out evaluation, so
    that held-out vehicles do not choose the sections they are scored on.
    """
    opts = recorded_options(config)
    road = tuple(float(v) for v in config.get("road", ROAD))
    if len(road) != 2:
        raise InputError(f"sections config: road: must be two numbers, got {list(road)}")
    y = traj["y"].to_numpy(np.float64)
    try:
        counts = atom_counts(y, traj["state"].to_numpy(), traj["action"].to_numpy(),
                             n_states, n_actions, road=(road[0], road[1]), atom=opts.atom)
    except ValueError as exc:
        raise InputError(f"sections: {exc}") from None
    out, _ = _find_sections(counts, traj, opts, (road[0], road[1]))
    return np.asarray(out["bounds"], dtype=np.float64)


def _find_sections(counts: np.ndarray, traj: pd.DataFrame, opts: SectionsOptions,
                   road: tuple[float, float]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The method-specific part of :func:`sections_run`: (result dict, config dict)."""
    method, atom, seed, unseen = opts.method, opts.atom, opts.seed, opts.unseen
    epsilon, delta, max_rounds, into = opts.epsilon, opts.delta, opts.max_rounds, opts.into
    min_length_ft, min_support = opts.min_length_ft, opts.min_support
    test_level, n_draws = opts.test_level, opts.n_draws
    max_sections, criterion, n_folds = opts.max_sections, opts.criterion, opts.n_folds
    alpha, segment_min_length_ft = opts.alpha, opts.segment_min_length_ft
    test_null, k_rule = opts.test_null, opts.k_rule
    S, A = counts.shape[1:]
    y = traj["y"].to_numpy(np.float64)
    state = traj["state"].to_numpy()
    action = traj["action"].to_numpy()
    ms = default_min_support(S, A) if min_support is None else int(min_support)
    config: dict[str, Any] = {
        "method": method, "road": list(road), "atom": atom, "seed": seed,
        "n_states": S, "n_actions": A, "n_pairs": int(counts.sum()),
        "n_vehicles": int(traj["vehicle"].nunique()),
    }
    out: dict[str, Any] = {"method": method}
    if method == "splitmerge":
        trace: list[dict[str, Any]] = []
        raw = split_merge(counts, epsilon=epsilon, delta=delta, max_rounds=max_rounds,
                          unseen=unseen, trace=trace)
        short = adjust(raw, counts, min_length_ft=min_length_ft, min_support=ms, atom=atom,
                       into=into, unseen=unseen)
        adj, p_next = merge_indistinct(short, y, state, action, traj["vehicle"].to_numpy(), S, A,
                                       level=test_level, n_draws=n_draws, seed=seed, road=road,
                                       atom=atom, unseen=unseen, null=test_null,
                                       min_length_ft=min_length_ft)
        rounds = [{"round": t["round"], "n_after_split": t["n_after_split"],
                   "cuts_after_split": [road[0] + i * atom for i in t["cuts_after_split"]],
                   "cuts_after_merge": [road[0] + i * atom for i in t["cuts_after_merge"]],
                   "stop": t["stop"]} for t in trace]
        out.update(bounds=atoms_to_ft(adj, road=road, atom=atom),
                   raw_bounds=atoms_to_ft(raw, road=road, atom=atom),
                   support=_support(counts, adj), raw_support=_support(counts, raw),
                   scores={"spread": cluster_spreads(counts, adj, unseen=unseen),
                           "raw_spread": cluster_spreads(counts, raw, unseen=unseen),
                           "distance_to_next": neighbour_distances(counts, adj, unseen=unseen),
                           "p_next": [None if math.isnan(v) else v for v in p_next],
                           "bounds_before_test": atoms_to_ft(short, road=road, atom=atom),
                           "stop": trace[-1]["stop"], "rounds": rounds})
        config.update(epsilon=epsilon, delta=delta, max_rounds=max_rounds, unseen=unseen,
                      adjust={"rule": ADJUST_RULE, "min_length_ft": min_length_ft,
                              "min_support": ms, "into": into,
                              "test": {"rule": TEST_RULE, "level": test_level,
                                       "n_draws": n_draws, "seed": seed, "null": test_null,
                                       "null_rule": SCAN_RULE if test_null == "scan" else None}})
    else:
        folds = fold_counts(y, state, action, traj["vehicle"].to_numpy(), S, A,
                            n_folds=n_folds, seed=seed, road=road, atom=atom)
        min_atoms = max(1, math.ceil(segment_min_length_ft / atom - 1e-9))
        seg = segment(counts, max_sections=max_sections, criterion=criterion, folds=folds,
                      alpha=alpha, min_atoms=min_atoms, seed=seed, road=road, atom=atom,
                      rule=k_rule)
        out.update(bounds=seg.bounds, raw_bounds=seg.bounds, support=_support(counts, seg.cuts),
                   raw_support=_support(counts, seg.cuts),
                   scores={str(k): v for k, v in seg.scores.items()},
                   bounds_by_k={str(k): v for k, v in seg.bounds_by_k.items()},
                   loglik_by_k={str(k): v for k, v in seg.loglik.items()},
                   se_by_k={str(k): v for k, v in seg.se.items()} or None,
                   fold_scores_by_k={str(k): v for k, v in seg.fold_scores.items()} or None,
                   best_k=seg.best_k)
        heldout = criterion == "heldout"
        config.update(criterion=criterion, max_sections=max_sections,
                      n_folds=n_folds if heldout else None,
                      folds="whole vehicles, shuffled with seed, dealt round-robin" if heldout else None,
                      alpha=alpha, min_length_ft=min_atoms * atom if min_atoms > 1 else 0.0,
                      k=seg.k, k_rule=seg.rule,
                      k_rule_text=K_RULE_TEXT if seg.rule == "1se" else None)
    return out, config
