"""Speed and behaviour of mergeirl.sections; prints one JSON object to stdout.

    python benchmarks/bench_sections.py [--pairs 500000] [--seeds 10] [--sim-seeds 10]
                                        [--transition-seeds 3]

Both methods run as the ``sections`` stage runs them by default: ``segment`` with sections
of at least 50 ft and K by the one-standard-error rule, ``splitmerge`` with the neighbour
test's scan null (the fixed-cut null and the best K reported beside them).

* ``timing``: atom counts, split-merge (+ adjust + the neighbour test, scan and fixed
  null), the optimal segmentation (held-out and BIC) and the change view on about
  ``--pairs`` state-action pairs over the thesis's 154 x 7 state-action space (numba
  compile time reported apart).
* ``hellinger_bias``: the mean Eq 3.1 distance of an n-draw empirical action distribution
  from the true one, for the simulator's pre-merge policy averaged over states -- why the
  spread of a homogeneous cluster of 2.5 ft atoms is far from 0.
* ``noise_floor``: the spread of single-policy data (no task structure at all) as the data
  grow, for each unseen-state rule.
* ``single_policy``: how often split-merge and segment split single-policy data, over
  ``--seeds`` seeds of a direct synthetic generator and ``--sim-seeds`` simulator runs.
* ``simulated``: both methods on simulated data with bounds 0/440/840/1200 and 0/300/700/1200
  (split-merge with and without :func:`mergeirl.sections.merge_indistinct`).
* ``neighbour_test_calibration``: p-values of fixed cuts on single-policy simulated data,
  and of the cut where single-policy data differ most (the direct generator), by null.
* ``transition``: both methods on the simulator with wider transitions between the
  sections' policies (``transition_ft`` 0, 10, 20, 40, 60), ``--transition-seeds`` seeds.
* ``change_view``: in every simulated run, whether each true bound's 50 ft bin is above its
  noise band, and how many bins elsewhere are.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from mergeirl import sections as sec  # noqa: E402
from mergeirl.statespace import thesis  # noqa: E402
from test_sections import synth  # noqa: E402  (the tests' direct generator)

SS = thesis()
S, A = SS.n_states, SS.n_actions


def _timed(fn, *args, **kw):
    t = time.perf_counter()
    out = fn(*args, **kw)
    return out, round(time.perf_counter() - t, 3)


def timing(pairs: int) -> dict:
    # warm-up (numba compile or cache load) on a small problem, reported apart
    small = synth(0, n_vehicles=20, n_states=S)
    c_small = sec.atom_counts(small["y"], small["state"], small["action"], S, A)
    _, compile_s = _timed(lambda: (sec.segment(c_small), sec.segment(c_small, criterion="bic")))
    n_veh = max(10, int(round(pairs / 330)))
    df = synth(1, n_vehicles=n_veh, n_states=S)
    y, s, a, v = (df[c].to_numpy() for c in ("y", "state", "action", "vehicle"))
    counts, t_counts = _timed(sec.atom_counts, y, s, a, S, A)
    folds, t_folds = _timed(sec.fold_counts, y, s, a, v, S, A)
    raw, t_sm = _timed(sec.split_merge, counts)
    adj, t_adj = _timed(sec.adjust, raw, counts)
    (tested, _), t_test = _timed(sec.merge_indistinct, adj, y, s, a, v, S, A)
    (tested_f, _), t_test_f = _timed(sec.merge_indistinct, adj, y, s, a, v, S, A, null="fixed")
    seg_h, t_h = _timed(sec.segment, counts, folds=folds, min_atoms=20)
    seg_b, t_b = _timed(sec.segment, counts, criterion="bic", min_atoms=20)
    _, t_view = _timed(sec.change_view, y, s, a, v, S, A)
    return {"pairs": int(len(df)), "pairs_on_road": int(counts.sum()), "vehicles": n_veh,
            "n_states": S, "n_actions": A, "compile_or_cache_load_s": compile_s,
            "atom_counts_s": t_counts, "fold_counts_s": t_folds,
            "split_merge_s": t_sm, "adjust_s": t_adj, "raw_clusters": len(raw),
            "sections_after_adjust": len(adj), "merge_indistinct_scan_s": t_test,
            "sections_after_test": len(tested), "merge_indistinct_fixed_s": t_test_f,
            "sections_after_fixed_test": len(tested_f), "change_view_s": t_view,
            "segment_heldout_s": t_h, "segment_heldout_k": seg_h.k,
            "segment_bic_s": t_b, "segment_bic_k": seg_b.k}


def hellinger_bias() -> dict:
    from mergeirl.simulate import section_styles, true_model

    pol = true_model(SS, section_styles(3), seed=0)["policies"][0]  # pre-merge
    rng = np.random.default_rng(0)
    out = {}
    for n in (1, 2, 3, 5, 10, 20, 50, 100):
        draws = rng.multinomial(n, pol, size=(200, S)) / n
        out[str(n)] = round(float(sec.hellinger(draws, pol[None]).mean()), 3)
    return {"policy": "simulator pre-merge, mean over 154 states", "mean_H_by_draws": out}


def noise_floor() -> list[dict]:
    rows = []
    for n_veh in (250, 500, 1500, 6000, 24000):
        df = synth(2, n_vehicles=n_veh, n_states=S, single=True)
        c = sec.atom_counts(df["y"], df["state"], df["action"], S, A)
        row = {"vehicles": n_veh, "pairs_per_atom": round(float(c.sum() / c.shape[0]), 1),
               "seen_states_per_atom": round(float((c.sum(-1) > 0).sum(1).mean()), 1)}
        for u in sec.UNSEEN_RULES:
            row[f"spread_{u}"] = round(sec.cluster_spreads(c, [(0, c.shape[0])], unseen=u)[0], 3)
        rows.append(row)
    return rows


def _both(counts, folds, df, truth=None) -> dict:
    trace: list = []
    args = (df["y"], df["state"], df["action"], df["vehicle"], S, A)
    raw = sec.split_merge(counts, trace=trace)
    short = sec.adjust(raw, counts)
    t0 = time.perf_counter()
    adj, p_next = sec.merge_indistinct(short, *args)
    t_scan = time.perf_counter() - t0
    fixed, p_fixed = sec.merge_indistinct(short, *args, null="fixed")
    seg = sec.segment(counts, folds=folds, min_atoms=20)
    segb = sec.segment(counts, criterion="bic", min_atoms=20)
    inner = lambda b: [x[0] for x in b[1:]]  # noqa: E731
    extra = {}
    if truth is not None:
        b = [round(x / 2.5) for x in truth]
        extra["true_section_spreads"] = [round(x, 3) for x in sec.cluster_spreads(
            counts, list(zip(b[:-1], b[1:], strict=True)))]
        view = sec.change_view(*args)
        above = view["distance"] > view["band"]
        own = [int(np.searchsorted(view["hi"], x, side="right")) for x in truth[1:-1]]
        near = np.zeros(above.size, bool)
        for x in truth[1:-1]:
            near |= (view["lo"] - 50.0 <= x) & (x < view["hi"] + 50.0)
        extra["change_view_bound_bins_above_band"] = [bool(above[k]) for k in own]
        extra["change_view_bins_above_band_elsewhere"] = int(above[~near].sum())
        extra["change_view_bins_elsewhere"] = int((~near).sum())
    lengths = [hi - lo for lo, hi in seg.bounds]
    return {"pairs": int(counts.sum()), **extra,
            "splitmerge_raw": len(raw), "splitmerge_stop": trace[-1]["stop"],
            "splitmerge_rounds": len(trace),
            "splitmerge_inner": inner(sec.atoms_to_ft(adj)),
            "splitmerge_p_next": [round(x, 3) for x in p_next],
            "splitmerge_scan_test_s": round(t_scan, 2),
            "splitmerge_inner_fixed_null": inner(sec.atoms_to_ft(fixed)),
            "splitmerge_p_next_fixed_null": [round(x, 3) for x in p_fixed],
            "splitmerge_inner_without_test": inner(sec.atoms_to_ft(short)),
            "splitmerge_whole_road_spread": round(sec.cluster_spreads(counts, [(0, 480)])[0], 3),
            "segment_heldout_inner": inner(seg.bounds),
            "segment_heldout_best_k": seg.best_k,
            "segment_heldout_inner_best_k": inner(seg.bounds_by_k[seg.best_k]),
            "segment_shortest_section_ft": min(lengths),
            "segment_bic_inner": inner(segb.bounds)}


def _sim(seed: int, bounds, single: bool, **kw):
    from mergeirl.simulate import simulate

    df = simulate(seed=seed, n_vehicles=1500, sections=bounds, single_policy=single, **kw).car_a
    y, s, a, v = (df[c].to_numpy() for c in ("y", "state", "action", "vehicle"))
    return sec.atom_counts(y, s, a, S, A), sec.fold_counts(y, s, a, v, S, A, seed=seed), df


def single_policy(seeds: int, sim_seeds: int) -> dict:
    direct = []
    for seed in range(seeds):
        df = synth(100 + seed, n_vehicles=1500, n_states=S, single=True)
        y, s, a, v = (df[c].to_numpy() for c in ("y", "state", "action", "vehicle"))
        direct.append(_both(sec.atom_counts(y, s, a, S, A), sec.fold_counts(y, s, a, v, S, A), df))
    sim = [_both(*_sim(seed, (0.0, 440.0, 840.0, 1200.0), True)) for seed in range(sim_seeds)]

    def rate(rows, key):
        return f"{sum(len(r[key]) > 0 for r in rows)}/{len(rows)}"

    return {"direct_generator": {"runs": direct,
                                 "splitmerge_splits": rate(direct, "splitmerge_inner"),
                                 "splitmerge_fixed_null_splits": rate(direct, "splitmerge_inner_fixed_null"),
                                 "splitmerge_without_test_splits": rate(direct, "splitmerge_inner_without_test"),
                                 "segment_heldout_splits": rate(direct, "segment_heldout_inner"),
                                 "segment_bic_splits": rate(direct, "segment_bic_inner")},
            "simulator": {"runs": sim, "splitmerge_splits": rate(sim, "splitmerge_inner"),
                          "splitmerge_fixed_null_splits": rate(sim, "splitmerge_inner_fixed_null"),
                          "splitmerge_without_test_splits": rate(sim, "splitmerge_inner_without_test"),
                          "segment_heldout_splits": rate(sim, "segment_heldout_inner"),
                          "segment_bic_splits": rate(sim, "segment_bic_inner")}}


def neighbour_test_calibration(seeds: int) -> dict:
    """p-values of fixed cuts (chosen before looking) on single-policy simulated data, and of
    the cut where single-policy data of the direct generator differ most."""
    from mergeirl.simulate import simulate

    cuts = [(0, 40, 160), (120, 148, 176), (200, 228, 280), (280, 300, 336), (300, 330, 400),
            (100, 200, 300), (40, 80, 120), (350, 380, 420)]
    out: dict = {"fixed": {}, "scan": {}}
    for seed in range(2):
        df = simulate(seed=seed, n_vehicles=1500, single_policy=True).car_a
        args = (df["y"], df["state"], df["action"], df["vehicle"], S, A)
        for null in ("fixed", "scan"):
            out[null][str(seed)] = [round(sec.neighbour_test(*args, *c, seed=1, null=null)[1], 3)
                                    for c in cuts]
    chosen: dict = {"fixed": [], "scan": []}
    for seed in range(3 * seeds):
        df = synth(200 + seed, n_vehicles=400, single=True, n_states=20)
        y, s, a, v = (df[c].to_numpy() for c in ("y", "state", "action", "vehicle"))
        c = sec.atom_counts(y, s, a, 20, 7)
        cum = np.concatenate([np.zeros((1, 20, 7)), np.cumsum(c, 0)])
        cand = list(range(20, 461, 4))
        d = [sec.section_distance(cum[k], cum[480] - cum[k]) for k in cand]
        mid = cand[int(np.nanargmax(d))]
        for null in chosen:
            chosen[null].append(round(sec.neighbour_test(y, s, a, v, 20, 7, 0, mid, 480,
                                                         n_draws=99, seed=seed, null=null)[1], 3))
    return {"cuts_ft": [[x * sec.ATOM for x in c] for c in cuts], "p_by_seed": out,
            "chosen_cut": {"how": "the cut (every 10 ft, both sides >= 50 ft) with the largest "
                                  "distance on single-policy data of the direct generator "
                                  "(400 vehicles, 20 states), 99 draws",
                           **{f"{k}_p": sorted(v) for k, v in chosen.items()},
                           **{f"{k}_share_at_most_0.05": f"{sum(x <= 0.05 for x in v)}/{len(v)}"
                              for k, v in chosen.items()}}}


def _hits(inner, truth) -> bool:
    return len(inner) == len(truth) and all(abs(a - b) <= 25.0 for a, b in zip(inner, truth, strict=True))


def _summary(runs, truth) -> dict:
    return {
        "splitmerge_exact_within_25ft": f"{sum(_hits(r['splitmerge_inner'], truth) for r in runs)}/{len(runs)}",
        "splitmerge_fixed_null_exact_within_25ft": f"{sum(_hits(r['splitmerge_inner_fixed_null'], truth) for r in runs)}/{len(runs)}",
        "segment_heldout_exact_within_25ft": f"{sum(_hits(r['segment_heldout_inner'], truth) for r in runs)}/{len(runs)}",
        "segment_heldout_best_k_exact_within_25ft": f"{sum(_hits(r['segment_heldout_inner_best_k'], truth) for r in runs)}/{len(runs)}",
        "segment_bic_exact_within_25ft": f"{sum(_hits(r['segment_bic_inner'], truth) for r in runs)}/{len(runs)}"}


def transition(seeds: int) -> dict:
    """Both methods on the simulator as the policies blend over wider stretches."""
    from mergeirl.simulate import SimulateOptions

    bounds = (0.0, 440.0, 840.0, 1200.0)
    out = {"default_transition_ft": SimulateOptions().transition_ft}
    for tf in (0.0, 10.0, 20.0, 40.0, 60.0):
        runs = [_both(*_sim(seed, bounds, False, transition_ft=tf)) for seed in range(seeds)]
        out[f"{tf:g}"] = {**_summary(runs, list(bounds[1:-1])),
                          "segment_heldout_inner": [r["segment_heldout_inner"] for r in runs],
                          "splitmerge_inner": [r["splitmerge_inner"] for r in runs]}
    return out


def simulated(sim_seeds: int) -> dict:
    from mergeirl.simulate import SimulateOptions

    out: dict = {"transition_ft": SimulateOptions().transition_ft}
    for bounds in ((0.0, 440.0, 840.0, 1200.0), (0.0, 300.0, 700.0, 1200.0)):
        runs = [_both(*_sim(seed, bounds, False), truth=bounds) for seed in range(sim_seeds)]
        truth = list(bounds[1:-1])
        out["/".join(f"{b:g}" for b in bounds)] = {
            **_summary(runs, truth),
            "segment_shortest_section_ft": min(r["segment_shortest_section_ft"] for r in runs),
            "change_view_bound_bins_above_band": f"{sum(sum(r['change_view_bound_bins_above_band']) for r in runs)}/{sum(len(r['change_view_bound_bins_above_band']) for r in runs)}",
            "change_view_bins_above_band_elsewhere": f"{sum(r['change_view_bins_above_band_elsewhere'] for r in runs)}/{sum(r['change_view_bins_elsewhere'] for r in runs)}",
            "splitmerge_without_test_exact_within_25ft": f"{sum(_hits(r['splitmerge_inner_without_test'], truth) for r in runs)}/{len(runs)}",
            "splitmerge_every_true_bound_found": f"{sum(all(any(abs(a - b) <= 25 for a in r['splitmerge_inner']) for b in truth) for r in runs)}/{len(runs)}",
            "runs": runs}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=500_000)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--sim-seeds", type=int, default=10)
    p.add_argument("--transition-seeds", type=int, default=3)
    args = p.parse_args()
    out = {"timing": timing(args.pairs), "hellinger_bias": hellinger_bias(),
           "noise_floor": noise_floor(), "single_policy": single_policy(args.seeds, args.sim_seeds),
           "simulated": simulated(args.sim_seeds),
           "neighbour_test_calibration": neighbour_test_calibration(args.seeds),
           "transition": transition(args.transition_seeds)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
