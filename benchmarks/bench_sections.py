"""Speed and behaviour of mergeirl.sections; prints one JSON object to stdout.

    python benchmarks/bench_sections.py [--pairs 500000] [--seeds 10] [--sim-seeds 10]

* ``timing``: atom counts, split-merge (+ adjust + the neighbour test) and the optimal segmentation (held-out
  and BIC) on about ``--pairs`` state-action pairs over the thesis's 154 x 7 state-action
  space (numba compile time reported apart).
* ``hellinger_bias``: the mean Eq 3.1 distance of an n-draw empirical action distribution
  from the true one, for the simulator's pre-merge policy averaged over states -- why the
  spread of a homogeneous cluster of 2.5 ft atoms is far from 0.
* ``noise_floor``: the spread of single-policy data (no task structure at all) as the data
  grow, for each unseen-state rule.
* ``single_policy``: how often split-merge and segment split single-policy data, over
  ``--seeds`` seeds of a direct synthetic generator and ``--sim-seeds`` simulator runs.
* ``simulated``: both methods on simulated data with bounds 0/440/840/1200 and 0/300/700/1200
  (split-merge with and without :func:`mergeirl.sections.merge_indistinct`).
* ``neighbour_test_calibration``: p-values of fixed cuts on single-policy simulated data.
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
    seg_h, t_h = _timed(sec.segment, counts, folds=folds)
    seg_b, t_b = _timed(sec.segment, counts, criterion="bic")
    return {"pairs": int(len(df)), "pairs_on_road": int(counts.sum()), "vehicles": n_veh,
            "n_states": S, "n_actions": A, "compile_or_cache_load_s": compile_s,
            "atom_counts_s": t_counts, "fold_counts_s": t_folds,
            "split_merge_s": t_sm, "adjust_s": t_adj, "raw_clusters": len(raw),
            "sections_after_adjust": len(adj), "merge_indistinct_s": t_test,
            "sections_after_test": len(tested),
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
    raw = sec.split_merge(counts, trace=trace)
    short = sec.adjust(raw, counts)
    adj, p_next = sec.merge_indistinct(short, df["y"], df["state"], df["action"], df["vehicle"],
                                       S, A)
    seg = sec.segment(counts, folds=folds)
    segb = sec.segment(counts, criterion="bic")
    inner = lambda b: [x[0] for x in b[1:]]  # noqa: E731
    extra = {}
    if truth is not None:
        b = [round(x / 2.5) for x in truth]
        extra["true_section_spreads"] = [round(x, 3) for x in sec.cluster_spreads(
            counts, list(zip(b[:-1], b[1:], strict=True)))]
    return {"pairs": int(counts.sum()), **extra,
            "splitmerge_raw": len(raw), "splitmerge_stop": trace[-1]["stop"],
            "splitmerge_rounds": len(trace),
            "splitmerge_inner": inner(sec.atoms_to_ft(adj)),
            "splitmerge_p_next": [round(x, 3) for x in p_next],
            "splitmerge_inner_without_test": inner(sec.atoms_to_ft(short)),
            "splitmerge_whole_road_spread": round(sec.cluster_spreads(counts, [(0, 480)])[0], 3),
            "segment_heldout_inner": inner(seg.bounds),
            "segment_bic_inner": inner(segb.bounds)}


def _sim(seed: int, bounds, single: bool):
    from mergeirl.simulate import simulate

    df = simulate(seed=seed, n_vehicles=1500, sections=bounds, single_policy=single).car_a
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
                                 "splitmerge_without_test_splits": rate(direct, "splitmerge_inner_without_test"),
                                 "segment_heldout_splits": rate(direct, "segment_heldout_inner"),
                                 "segment_bic_splits": rate(direct, "segment_bic_inner")},
            "simulator": {"runs": sim, "splitmerge_splits": rate(sim, "splitmerge_inner"),
                          "splitmerge_without_test_splits": rate(sim, "splitmerge_inner_without_test"),
                          "segment_heldout_splits": rate(sim, "segment_heldout_inner"),
                          "segment_bic_splits": rate(sim, "segment_bic_inner")}}


def neighbour_test_calibration() -> dict:
    """p-values of fixed cuts (chosen before looking) on single-policy simulated data."""
    from mergeirl.simulate import simulate

    cuts = [(0, 40, 160), (120, 148, 176), (200, 228, 280), (280, 300, 336), (300, 330, 400),
            (100, 200, 300), (40, 80, 120), (350, 380, 420)]
    out = {}
    for seed in range(2):
        df = simulate(seed=seed, n_vehicles=1500, single_policy=True).car_a
        args = (df["y"], df["state"], df["action"], df["vehicle"], S, A)
        out[str(seed)] = [round(sec.neighbour_test(*args, *c, seed=1)[1], 3) for c in cuts]
    return {"cuts_ft": [[x * sec.ATOM for x in c] for c in cuts], "p_by_seed": out}


def _hits(inner, truth) -> bool:
    return len(inner) == len(truth) and all(abs(a - b) <= 25.0 for a, b in zip(inner, truth, strict=True))


def simulated(sim_seeds: int) -> dict:
    out = {}
    for bounds in ((0.0, 440.0, 840.0, 1200.0), (0.0, 300.0, 700.0, 1200.0)):
        runs = [_both(*_sim(seed, bounds, False), truth=bounds) for seed in range(sim_seeds)]
        truth = list(bounds[1:-1])
        out["/".join(f"{b:g}" for b in bounds)] = {
            "splitmerge_exact_within_25ft": f"{sum(_hits(r['splitmerge_inner'], truth) for r in runs)}/{len(runs)}",
            "splitmerge_without_test_exact_within_25ft": f"{sum(_hits(r['splitmerge_inner_without_test'], truth) for r in runs)}/{len(runs)}",
            "splitmerge_every_true_bound_found": f"{sum(all(any(abs(a - b) <= 25 for a in r['splitmerge_inner']) for b in truth) for r in runs)}/{len(runs)}",
            "segment_heldout_exact_within_25ft": f"{sum(_hits(r['segment_heldout_inner'], truth) for r in runs)}/{len(runs)}",
            "segment_bic_exact_within_25ft": f"{sum(_hits(r['segment_bic_inner'], truth) for r in runs)}/{len(runs)}",
            "runs": runs}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=500_000)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--sim-seeds", type=int, default=10)
    args = p.parse_args()
    out = {"timing": timing(args.pairs), "hellinger_bias": hellinger_bias(),
           "noise_floor": noise_floor(), "single_policy": single_policy(args.seeds, args.sim_seeds),
           "simulated": simulated(args.sim_seeds),
           "neighbour_test_calibration": neighbour_test_calibration()}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
