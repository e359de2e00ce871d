"""Car-A features: the leader join, gap fallbacks, relvel, accel, drops and trajectories."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mergeirl.features import DROP_REASONS, OUTPUT_COLUMNS, car_a_frames, segment

BASE = {"local_y": 100.0, "length": 15.0, "vel": 30.0, "acc": 0.0, "lane": 6, "preceding": 0,
        "space_headway": 0.0}


def table(*rows: dict) -> pd.DataFrame:
    df = pd.DataFrame([{**BASE, **r} for r in rows])
    for c in ("vehicle", "frame", "lane", "preceding"):
        df[c] = df[c].astype(np.int64)
    return df


def one(df: pd.DataFrame, vehicle: int, frame: int) -> pd.Series:
    sel = df[(df["vehicle"] == vehicle) & (df["frame"] == frame)]
    assert len(sel) == 1
    return sel.iloc[0]


def test_leader_join_gap_relvel_accel() -> None:
    df = table({"vehicle": 1, "frame": 5, "local_y": 200.0, "length": 16.0, "vel": 25.0, "lane": 5},
               {"vehicle": 2, "frame": 5, "local_y": 150.0, "vel": 30.0, "acc": -1.25,
                "preceding": 1, "space_headway": 48.0},
               {"vehicle": 1, "frame": 6, "local_y": 260.0, "length": 16.0, "vel": 10.0})
    car, dropped = car_a_frames(df)
    assert list(car.columns) == list(OUTPUT_COLUMNS)
    assert len(car) == 1
    r = car.iloc[0]
    # the leader is in lane 5 and its row is used as is; its frame-6 row is not used
    assert r["vehicle"] == 2 and r["frame"] == 5 and r["y"] == 150.0 and r["vel"] == 30.0
    assert r["gap"] == pytest.approx(48.0 - 16.0)
    assert r["relvel"] == pytest.approx(30.0 - 25.0)
    assert r["accel"] == -1.25
    # vehicle 1 has no leader in lane 6 (frame 6) and is not in lane 6 in frame 5
    assert dropped == {"no_leader": 1, "leader_missing_in_frame": 0, "missing_value": 0}


@pytest.mark.parametrize("headway", [0.0, np.nan])
def test_gap_falls_back_to_local_y(headway: float) -> None:
    df = table({"vehicle": 1, "frame": 5, "local_y": 212.5, "length": 16.0},
               {"vehicle": 2, "frame": 5, "local_y": 150.0, "preceding": 1,
                "space_headway": headway})
    car, _ = car_a_frames(df)
    assert car["gap"].iloc[0] == pytest.approx(212.5 - 150.0 - 16.0)


def test_zero_leader_length_uses_default_length() -> None:
    df = table({"vehicle": 1, "frame": 5, "local_y": 212.5, "length": 0.0},
               {"vehicle": 2, "frame": 5, "local_y": 150.0, "length": 0.0, "preceding": 1,
                "space_headway": 60.0},
               {"vehicle": 1, "frame": 6, "local_y": 215.0, "length": 0.0},
               {"vehicle": 2, "frame": 6, "local_y": 152.0, "preceding": 1})
    car, _ = car_a_frames(df)
    assert one(car, 2, 5)["gap"] == pytest.approx(60.0 - 14.0)
    assert one(car, 2, 6)["gap"] == pytest.approx(215.0 - 152.0 - 14.0)  # both fallbacks
    car, _ = car_a_frames(df, default_length=10.0)
    assert one(car, 2, 5)["gap"] == pytest.approx(50.0)
    with pytest.raises(ValueError, match="default_length"):
        car_a_frames(df, default_length=0.0)


def test_negative_gap_is_kept() -> None:
    df = table({"vehicle": 1, "frame": 5, "local_y": 160.0, "length": 16.0},
               {"vehicle": 2, "frame": 5, "local_y": 150.0, "preceding": 1, "space_headway": 10.0})
    car, _ = car_a_frames(df)
    assert car["gap"].iloc[0] == pytest.approx(-6.0)


def test_drop_reasons() -> None:
    df = table({"vehicle": 1, "frame": 5},  # no leader
               {"vehicle": 2, "frame": 5, "preceding": 9},  # 9 has no row in frame 5
               {"vehicle": 9, "frame": 6, "lane": 7},
               {"vehicle": 3, "frame": 5, "preceding": 1, "vel": np.nan, "space_headway": 30.0},
               {"vehicle": 4, "frame": 5, "preceding": 1, "space_headway": 30.0},
               {"vehicle": 5, "frame": 5, "preceding": 9, "lane": 7})  # not in lane 6
    car, dropped = car_a_frames(df)
    assert set(dropped) == set(DROP_REASONS)
    assert dropped == {"no_leader": 1, "leader_missing_in_frame": 1, "missing_value": 1}
    assert car["vehicle"].tolist() == [4]


def test_any_lane_by_option() -> None:
    df = table({"vehicle": 1, "frame": 5, "lane": 3, "local_y": 200.0},
               {"vehicle": 2, "frame": 5, "lane": 3, "preceding": 1, "space_headway": 50.0},
               {"vehicle": 3, "frame": 5, "lane": 6, "preceding": 1, "space_headway": 50.0})
    car3, d3 = car_a_frames(df, lane=3)
    assert car3["vehicle"].tolist() == [2] and d3["no_leader"] == 1
    car6, _ = car_a_frames(df)
    assert car6["vehicle"].tolist() == [3]


def test_trajectories_split_on_frame_gap_and_lane_change() -> None:
    rows = []
    for f in range(1, 21):  # vehicle 9 leads in lane 6 throughout
        rows.append({"vehicle": 9, "frame": f, "local_y": 400.0 + f})
        lane = 7 if 8 <= f <= 10 else 6  # vehicle 1 weaves into lane 7 and back
        if f != 15:  # and has no row in frame 15 (a frame gap)
            rows.append({"vehicle": 1, "frame": f, "lane": lane, "preceding": 9,
                         "space_headway": 50.0})
        if f <= 4:
            rows.append({"vehicle": 2, "frame": f, "preceding": 9, "space_headway": 60.0})
    car, dropped = car_a_frames(table(*rows))
    v1 = car[car["vehicle"] == 1]
    pieces = [g["frame"].tolist() for _, g in v1.groupby("trajectory")]
    assert pieces == [list(range(1, 8)), list(range(11, 15)), list(range(16, 21))]
    v2 = car[car["vehicle"] == 2]
    assert v2["trajectory"].nunique() == 1
    assert car["trajectory"].nunique() == 4  # unique across vehicles
    assert sorted(car["trajectory"].unique()) == [0, 1, 2, 3]
    assert dropped["no_leader"] == 20  # vehicle 9 itself


def test_dropped_frame_starts_a_new_trajectory() -> None:
    rows = [{"vehicle": 9, "frame": f, "local_y": 400.0} for f in range(1, 7) if f != 3]
    rows += [{"vehicle": 1, "frame": f, "preceding": 9, "space_headway": 50.0} for f in range(1, 7)]
    car, dropped = car_a_frames(table(*rows))
    v1 = car[car["vehicle"] == 1]
    assert dropped["leader_missing_in_frame"] == 1
    assert [g["frame"].tolist() for _, g in v1.groupby("trajectory")] == [[1, 2], [4, 5, 6]]


def test_output_sorted_and_typed() -> None:
    rows = [{"vehicle": v, "frame": f, "preceding": 9, "space_headway": 40.0}
            for v in (5, 3) for f in (4, 2, 3)]
    rows += [{"vehicle": 9, "frame": f, "local_y": 300.0} for f in (2, 3, 4)]
    car, _ = car_a_frames(table(*rows))
    assert car[["vehicle", "frame"]].values.tolist() == [[3, 2], [3, 3], [3, 4], [5, 2], [5, 3],
                                                          [5, 4]]
    assert car["trajectory"].tolist() == [0, 0, 0, 1, 1, 1]
    for c in ("vehicle", "trajectory", "frame"):
        assert car[c].dtype == np.int64


def test_empty_lane_and_duplicates() -> None:
    df = table({"vehicle": 1, "frame": 5, "lane": 7})
    car, dropped = car_a_frames(df)
    assert car.empty and list(car.columns) == list(OUTPUT_COLUMNS)
    assert car["trajectory"].dtype == np.int64 and sum(dropped.values()) == 0
    with pytest.raises(ValueError, match="repeated"):
        car_a_frames(table({"vehicle": 1, "frame": 5}, {"vehicle": 1, "frame": 5}))
    with pytest.raises(ValueError, match="lack columns"):
        car_a_frames(df.drop(columns=["space_headway"]))


def test_segment() -> None:
    v = np.array([1, 1, 1, 2, 2, 2, 2])
    f = np.array([1, 2, 4, 4, 5, 6, 8])
    assert segment(v, f).tolist() == [0, 0, 1, 2, 2, 2, 3]
    assert segment(v[:0], f[:0]).size == 0


def _reference(df: pd.DataFrame, lane: int, default_length: float) -> dict:
    """A row-by-row restatement of the rules, to check the vectorised join against."""
    by_key = {(r.vehicle, r.frame): r for r in df.itertuples()}
    out, dropped = {}, dict.fromkeys(DROP_REASONS, 0)
    for r in df.itertuples():
        if r.lane != lane:
            continue
        if r.preceding == 0:
            dropped["no_leader"] += 1
            continue
        lead = by_key.get((r.preceding, r.frame))
        if lead is None:
            dropped["leader_missing_in_frame"] += 1
            continue
        length = lead.length if lead.length > 0 else default_length
        headway = r.space_headway
        if headway == 0 or np.isnan(headway):
            headway = lead.local_y - r.local_y
        gap, relvel = headway - length, r.vel - lead.vel
        if not all(np.isfinite([gap, relvel, r.acc, r.local_y, r.vel])):
            dropped["missing_value"] += 1
            continue
        out[(r.vehicle, r.frame)] = (gap, relvel, r.acc)
    return {"out": out, "dropped": dropped}


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_matches_row_by_row_rules(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_veh, n_fr = 8, 12
    keys = [(v, f) for v in range(1, n_veh + 1) for f in range(1, n_fr + 1)
            if rng.random() < 0.7]
    n = len(keys)
    df = pd.DataFrame({
        "vehicle": np.array([k[0] for k in keys], dtype=np.int64),
        "frame": np.array([k[1] for k in keys], dtype=np.int64),
        "lane": rng.choice([5, 6, 6, 6, 7], n).astype(np.int64),
        "preceding": rng.integers(0, n_veh + 1, n).astype(np.int64),
        "local_y": rng.uniform(0, 1000, n),
        "length": rng.choice([0.0, 12.0, 15.5], n),
        "vel": np.where(rng.random(n) < 0.05, np.nan, rng.uniform(0, 60, n)),
        "acc": rng.uniform(-10, 10, n),
        "space_headway": rng.choice([0.0, np.nan, 33.0, 80.5], n),
    })
    df = df.sample(frac=1.0, random_state=seed % 1000).reset_index(drop=True)  # any order
    car, dropped = car_a_frames(df, default_length=13.0)
    ref = _reference(df, 6, 13.0)
    assert dropped == ref["dropped"]
    got = {(r.vehicle, r.frame): (r.gap, r.relvel, r.accel) for r in car.itertuples()}
    assert got.keys() == ref["out"].keys()
    for k, v in ref["out"].items():
        np.testing.assert_allclose(got[k], v, rtol=0, atol=1e-9)
    # trajectories: consecutive frames of one vehicle, and every break is a real break
    for _, g in car.groupby("trajectory"):
        assert g["vehicle"].nunique() == 1 and (np.diff(g["frame"]) == 1).all()
    nxt = car.shift(-1)
    same = (nxt["vehicle"] == car["vehicle"]) & (nxt["frame"] == car["frame"] + 1)
    assert ((nxt["trajectory"] == car["trajectory"]) == same).iloc[:-1].all()
