"""SUMO as a data source (docs/sumo.md): the FCD -> NGSIM conversion on a hand-written FCD
file, the network and demand the package writes, the options of ``--engine sumo``, and (with
``eclipse-sumo`` installed) a short SUMO run through ``mergeirl run``."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pandas as pd
import pytest

from mergeirl import sumo
from mergeirl.cli import main as cli_main
from mergeirl.features import car_a_frames
from mergeirl.ngsim import read_frames
from mergeirl.simulate import FRAME0, GLOBAL_TIME0, format_ngsim

FT = 0.3048

# three 0.1 s steps after a 10 s warm-up (the step at 9.9 s is before recording starts).
# vehicle 1 follows 2 in lane 6 (SUMO main_up_0), 3 drives in lane 5, 4 on the ramp (lane 7),
# 5 is behind the recorded road (x < 0), 6 is inside the junction (an internal lane of lane
# 6); at 10.2 s vehicle 2 changes to lane 5 and vehicle 1 stops.
FCD = """<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
    <timestep time="9.90">
        <vehicle id="1" x="29.000" y="-1.8" speed="10.000" acceleration="0.00" lane="main_up_0"/>
    </timestep>
    <timestep time="10.00">
        <vehicle id="1" x="30.480" y="-1.8" speed="10.000" acceleration="0.500" lane="main_up_0"/>
        <vehicle id="2" x="45.720" y="-1.8" speed="12.192" acceleration="-1.000" lane="main_up_0"/>
        <vehicle id="3" x="40.000" y="-5.5" speed="15.000" acceleration="0.000" lane="main_up_1"/>
        <vehicle id="4" x="20.000" y="-23.8" speed="13.000" acceleration="1.200" lane="ramp_0"/>
        <vehicle id="5" x="-3.000" y="-1.8" speed="20.000" acceleration="0.000" lane="main_up_0"/>
    </timestep>
    <timestep time="10.10">
        <vehicle id="1" x="31.480" y="-1.8" speed="0.000" acceleration="-3.000" lane="main_up_0"/>
        <vehicle id="2" x="46.940" y="-1.8" speed="12.092" acceleration="-1.000" lane="main_up_0"/>
        <vehicle id="3" x="41.500" y="-5.5" speed="15.000" acceleration="0.000" lane="main_up_1"/>
        <vehicle id="6" x="146.304" y="-1.8" speed="20.000" acceleration="0.000" lane=":acc_start_0_0"/>
    </timestep>
    <timestep time="10.20">
        <vehicle id="1" x="31.480" y="-1.8" speed="0.000" acceleration="0.000" lane="main_up_0"/>
        <vehicle id="2" x="48.150" y="-5.5" speed="12.000" acceleration="-0.900" lane="main_up_1"/>
        <vehicle id="3" x="43.000" y="-5.5" speed="15.000" acceleration="0.000" lane="main_up_1"/>
    </timestep>
</fcd-export>
"""

LANES = {"main_up_0": 6, "main_up_1": 5, "ramp_0": 7, ":acc_start_0_0": 6}


def _vehicles(n: int) -> pd.DataFrame:
    return pd.DataFrame({"vehicle": np.arange(1, n + 1), "length": np.full(n, 4.572),
                         "width": np.full(n, 1.8288), "v_class": [2, 2, 3, 2, 2, 2][:n]})


def _converted() -> pd.DataFrame:
    rows = sumo.read_fcd(io.BytesIO(FCD.encode()), LANES, begin=10.0, y_range=(0.0, 1600.0))
    return sumo.fcd_to_frames(rows, _vehicles(6), begin=10.0)


def _row(df: pd.DataFrame, vehicle: int, frame: int) -> pd.Series:
    hit = df[(df["vehicle"] == vehicle) & (df["frame"] == frame)]
    assert len(hit) == 1, (vehicle, frame)
    return hit.iloc[0]


def test_fcd_conversion_field_by_field():
    df = _converted()
    # recorded: from 10.0 s on, 0 <= y < 1600 ft; vehicle 5 (x < 0) and the 9.9 s step are not
    assert sorted(zip(df["vehicle"], df["frame"], strict=True)) == [
        (1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (2, 3), (3, 1), (3, 2), (3, 3), (4, 1), (6, 2)]
    assert list(df.columns) == ["vehicle", "frame", "total_frames", "global_time", "local_x",
                                "local_y", "global_x", "global_y", "length", "width", "v_class",
                                "vel", "acc", "lane", "preceding", "following", "space_headway",
                                "time_headway"]
    r = _row(df, 1, 1)
    assert r["frame"] == FRAME0 and r["global_time"] == GLOBAL_TIME0
    assert r["local_y"] == pytest.approx(100.0)  # 30.48 m
    assert r["local_x"] == pytest.approx(66.0)  # lane 6's centre: 12 ft lanes from the median
    assert r["vel"] == pytest.approx(32.808) and r["acc"] == pytest.approx(1.64)  # ft/s, ft/s^2
    assert r["length"] == pytest.approx(15.0) and r["width"] == pytest.approx(6.0)  # ft
    assert r["lane"] == 6 and r["preceding"] == 2 and r["following"] == 0
    assert r["space_headway"] == pytest.approx(50.0)  # (45.72 - 30.48) m, front to front
    assert r["time_headway"] == pytest.approx(round(50.0 / 32.808, 3))
    assert r["total_frames"] == 3
    r2 = _row(df, 2, 1)  # the leader: nobody ahead in lane 6, vehicle 1 behind
    assert (r2["preceding"], r2["following"], r2["space_headway"], r2["time_headway"]) == (
        0, 1, 0.0, 0.0)
    assert r2["vel"] == pytest.approx(40.0) and r2["acc"] == pytest.approx(-3.281)
    # frame 2: vehicle 1 stopped behind 2 -> Time_Headway 9999.99 as in NGSIM
    r = _row(df, 1, 2)
    assert r["global_time"] == GLOBAL_TIME0 + 100 and r["vel"] == 0.0
    assert r["space_headway"] == pytest.approx(round((46.94 - 31.48) / FT, 3))
    assert r["time_headway"] == 9999.99
    # frame 3: vehicle 2 changed to lane 5, ahead of 3 -> 1 has no leader, 3 follows 2
    r = _row(df, 1, 3)
    assert (r["preceding"], r["space_headway"], r["time_headway"]) == (0, 0.0, 0.0)
    r3 = _row(df, 3, 3)
    assert r3["lane"] == 5 and r3["local_x"] == pytest.approx(54.0) and r3["preceding"] == 2
    assert r3["space_headway"] == pytest.approx(round(48.15 / FT, 3) - round(43.0 / FT, 3))
    assert _row(df, 2, 3)["following"] == 3 and _row(df, 3, 2)["preceding"] == 0
    # the ramp is lane 7, the internal junction lane keeps its lane's number, v_Class carried
    r4 = _row(df, 4, 1)
    assert r4["lane"] == 7 and r4["preceding"] == 0 and r4["v_class"] == 2
    assert _row(df, 6, 2)["lane"] == 6 and _row(df, 3, 1)["v_class"] == 3
    # lanes are never shared across frames: vehicle 6 (frame 2) is no one's leader in frame 1
    assert 6 not in set(df.loc[df["frame"] == 1, "preceding"])


def test_converted_file_reads_back_as_ngsim(tmp_path):
    """The written file is a plain NGSIM native file: the reader takes it with no special case,
    and car A's gap is Space_Headway minus the leader's length."""
    df = _converted()
    path = sumo.write_ngsim_chunked(tmp_path / "t.txt", df, chunk=4)  # chunks of 4 rows
    assert path.read_bytes() == format_ngsim(df)
    back, _ = read_frames(path)
    for c in ("vehicle", "frame", "lane", "preceding", "following", "v_class", "total_frames"):
        assert back[c].tolist() == df[c].tolist(), c
    for c in ("local_y", "vel", "acc", "space_headway", "time_headway", "length"):
        assert np.allclose(back[c].to_numpy(), df[c].to_numpy()), c
    car, dropped = car_a_frames(back, lane=6)
    first = car[(car["vehicle"] == 1) & (car["frame"] == 1)].iloc[0]
    assert first["gap"] == pytest.approx(50.0 - 15.0)
    assert first["relvel"] == pytest.approx(32.808 - 40.0)
    assert dropped["no_leader"] == 3  # vehicle 2 (frames 1, 2), vehicle 1 (frame 3)


def test_bad_fcd_file_is_one_input_error(tmp_path):
    bad = tmp_path / "fcd.xml"
    bad.write_text("<fcd-export><timestep time='0'><vehicle id='1'")
    with pytest.raises(sumo.InputError, match="not SUMO FCD XML"):
        sumo.read_fcd(bad, LANES)


NET = """<net>
    <connection from="main_up" to="acc" fromLane="0" toLane="1" via=":acc_start_0_0"/>
    <connection from=":acc_start_0" to="acc" fromLane="0" toLane="1" via=":acc_start_9_0"/>
    <connection from="ramp" to="acc" fromLane="0" toLane="0" via=":acc_start_6_0"/>
    <connection from="acc" to="main_down" fromLane="1" toLane="0"/>
</net>
"""


def test_lane_numbers_follow_internal_lanes(tmp_path):
    net = tmp_path / "n.net.xml"
    net.write_text(NET)
    lanes = sumo.lane_numbers(net, sumo.SumoOptions(main_lanes=6))
    assert lanes["main_up_0"] == 6 and lanes["main_up_5"] == 1 and lanes["acc_1"] == 6
    assert lanes["acc_0"] == 7 and lanes["ramp_0"] == 7 and lanes["main_down_5"] == 1
    assert lanes[":acc_start_0_0"] == 6 and lanes[":acc_start_9_0"] == 6  # a chain
    assert lanes[":acc_start_6_0"] == 7
    three = sumo.edge_lane_numbers(sumo.SumoOptions(main_lanes=3, bottleneck=True))
    assert three["main_up_0"] == 6 and three["main_up_2"] == 4 and "main_up_3" not in three
    assert three["bottleneck_0"] == 6 and three["bottleneck_1"] == 5 and "bottleneck_2" not in three


def test_network_xml_has_the_merge_and_the_bottleneck():
    import xml.etree.ElementTree as ET

    opts = sumo.SumoOptions(bottleneck=True, bottleneck_ft=1750.0, acc_start_ft=500.0)
    xml = sumo.network_xml(opts)
    nodes = {n.get("id"): float(n.get("x")) for n in ET.fromstring(xml["nodes"])}
    assert nodes["acc_start"] == pytest.approx(500 * FT, abs=1e-3)
    assert nodes["acc_end"] == pytest.approx(900 * FT, abs=1e-3)
    assert nodes["bn"] == pytest.approx(1750 * FT, abs=1e-3)
    edges = {e.get("id"): e for e in ET.fromstring(xml["edges"])}
    assert [edges[k].get("numLanes") for k in ("main_up", "ramp", "acc", "main_down",
                                               "bottleneck")] == ["6", "1", "7", "6", "5"]
    assert float(edges["bottleneck"].get("speed")) == pytest.approx(25 * 0.44704, abs=1e-3)
    cons = [(c.get("from"), c.get("fromLane")) for c in ET.fromstring(xml["connections"])]
    assert ("acc", "0") not in cons and ("acc", "1") in cons  # the acceleration lane drops
    assert ("main_down", "5") not in cons and ("main_down", "4") in cons  # the median lane ends
    assert "bn" not in {n.get("id") for n in ET.fromstring(
        sumo.network_xml(sumo.SumoOptions())["nodes"])}


def test_demand_is_seeded_varies_and_draws_parameters_in_class_ranges():
    opts = sumo.SumoOptions(minutes=10, warmup=0, main_lanes=3)
    a = sumo.draw_demand(opts, np.random.default_rng(5))
    b = sumo.draw_demand(opts, np.random.default_rng(5))
    c = sumo.draw_demand(opts, np.random.default_rng(6))
    pd.testing.assert_frame_equal(a.vehicles, b.vehicles)
    assert not a.vehicles["depart"].equals(c.vehicles["depart"])
    veh = a.vehicles
    assert veh["vehicle"].tolist() == list(range(1, len(veh) + 1))
    assert np.all(np.diff(veh["depart"].to_numpy()) >= 0)
    assert set(veh["depart_lane"]) == {4, 5, 6, 7}
    rates = a.rates
    assert set(rates) == {"lane 6", "lane 5", "lane 4", "ramp"} and len(rates["lane 6"]) == 10
    assert max(rates["lane 6"]) > 1.2 * min(rates["lane 6"])  # varies over the run
    assert rates["lane 6"] != rates["lane 5"]  # and between lanes
    # about the mean demand: 3 lanes x 1400 + 600 veh/h for 10 minutes
    assert 0.75 * 800 < len(veh) < 1.25 * 800
    for dc in sumo.DRIVER_CLASSES:
        sel = veh[veh["class"] == dc.name]
        assert len(sel) > 0, dc.name
        assert set(sel["v_class"]) == {dc.v_class}
        for p in sumo.PARAM_NAMES:
            if p in dc.ranges:
                lo, hi = dc.ranges[p]
                assert sel[p].between(lo, hi).all(), (dc.name, p)
            else:
                assert sel[p].isna().all(), (dc.name, p)
    assert veh.groupby("class")["tau"].std().min() > 0  # drawn per vehicle, not per class


@pytest.mark.parametrize("argv, flag", [
    (["--engine", "sumo", "--vehicles", "100"], "--vehicles"),
    (["--engine", "sumo", "--sections", "0,600,1200"], "--sections"),
    (["--main-flow", "1000"], "--main-flow"),
    (["--bottleneck"], "--bottleneck"),
    (["--engine", "sumo", "--acc-start", "1000"], "--acc-end"),
    (["--engine", "sumo", "--ramp-start", "600"], "--ramp-start"),
    (["--engine", "sumo", "--ramp-start", "-2000"], "--ramp-start"),
    (["--engine", "sumo", "--minutes", "0"], "--minutes"),
    (["--engine", "sumo", "--minutes", "ten"], "--minutes"),
    (["--engine", "sumo", "--main-lanes", "7"], "--main-lanes"),
    (["--engine", "sumo", "--bottleneck", "--bottleneck-at", "800"], "--bottleneck-at"),
    (["--engine", "sumo", "--bottleneck", "--bottleneck-lanes", "7"], "--bottleneck-lanes"),
    (["--engine", "sumo", "--bottleneck-speed", "20"], "--bottleneck-speed"),
    (["--engine", "sumo", "--bottleneck", "--bottleneck-speed", "0"], "--bottleneck-speed"),
    (["--engine", "sumo", "--flow-variation", "1.5"], "--flow-variation"),
    (["--engine", "sumo", "--ramp-flow", "-5"], "--ramp-flow"),
    (["--engine", "sumo", "--seed", "2147483648"], "--seed"),
    (["--engine", "traci"], "--engine"),
])
def test_bad_sumo_options_are_one_line_exit_2(tmp_path, capsys, argv, flag):
    out = tmp_path / "out"
    try:
        code = cli_main(["simulate", "--out", str(out), *argv])
    except SystemExit as exc:  # argparse's own errors (a value that is no number)
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and flag in err and "error" in err, err
    assert not out.exists()


def test_without_sumo_one_line_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "sumo", None)  # `import sumo` fails
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setattr(sumo.shutil, "which", lambda name: None)
    out = tmp_path / "out"
    assert cli_main(["simulate", "--engine", "sumo", "--out", str(out), "--minutes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'mergeirl[sumo]'" in err
    assert not out.exists()


def _have_sumo() -> bool:
    try:
        sumo.find_sumo()
    except sumo.InputError:
        return False
    return True


needs_sumo = pytest.mark.skipif(not _have_sumo(),
                                reason="eclipse-sumo is not installed: pip install 'mergeirl[sumo]'")


SUMO_ARGS = ["simulate", "--engine", "sumo", "--minutes", "2", "--warmup", "30", "--seed", "4",
             "--bottleneck", "--quiet"]


@pytest.fixture(scope="module")
def sumo_out(tmp_path_factory: pytest.TempPathFactory):
    """Two recorded minutes of SUMO merge traffic with the bottleneck, written once."""
    out = tmp_path_factory.mktemp("sumo") / "out"
    assert cli_main([*SUMO_ARGS, "--out", str(out)]) == 0
    return out


@needs_sumo
def test_sumo_run_writes_an_ngsim_file_the_stages_take(sumo_out, tmp_path, capsys):
    """The SUMO run's NGSIM file: read by the package's reader as it is, lanes 1-7, 0.1 s
    frames, leaders in lane 6; the same seed writes the same file; `mergeirl extract` and
    `mergeirl sections` take it."""
    out = sumo_out
    frames, _ = read_frames(out / sumo.TRAJECTORIES_FILE)
    assert set(frames["lane"]) == {1, 2, 3, 4, 5, 6, 7}
    assert frames["frame"].min() == FRAME0 and frames["frame"].max() == FRAME0 + 1199
    assert frames["local_y"].between(0, 1600).all() and set(frames["v_class"]) <= {2, 3}
    lane6 = frames[frames["lane"] == 6]
    assert lane6["preceding"].gt(0).mean() > 0.5
    vehicles = pd.read_csv(out / sumo.VEHICLES_FILE)
    assert set(frames["vehicle"]) <= set(vehicles["vehicle"])
    scenario = json.loads((out / sumo.SCENARIO_JSON).read_text())
    assert scenario["seed"] == 4 and scenario["stats"]["merges_seen"] > 0
    assert scenario["stats"]["unknown_lane_rows"] == 0
    assert scenario["network"]["bottleneck"]["lanes"] == 5
    assert not (out / "sumo" / sumo.FCD_FILE).exists()  # removed once converted
    # seeded: the same seed writes the same file
    again = tmp_path / "again"
    capsys.readouterr()
    assert cli_main([*SUMO_ARGS, "--out", str(again)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[-3:] == [str(again / n) for n in (sumo.TRAJECTORIES_FILE, sumo.VEHICLES_FILE,
                                                     sumo.SCENARIO_JSON)]
    assert (again / sumo.TRAJECTORIES_FILE).read_bytes() == (
        out / sumo.TRAJECTORIES_FILE).read_bytes()

    run = tmp_path / "run"
    assert cli_main(["extract", str(out / sumo.TRAJECTORIES_FILE), "--run", str(run),
                     "--samples", "20", "--no-progress"]) == 0
    assert json.loads((run / "extract.json").read_text())["frames"] > 1000
    assert cli_main(["sections", str(run)]) == 0
    bounds = json.loads((run / "sections.json").read_text())["bounds"]
    assert bounds[0][0] == 0.0 and bounds[-1][1] == 1200.0


@needs_sumo
@pytest.mark.slow  # the evaluate stage's model comparison takes minutes
@pytest.mark.filterwarnings("ignore:likelihood weighting")
def test_sumo_run_end_to_end_through_mergeirl_run(sumo_out, tmp_path, capsys):
    """`mergeirl run` takes the SUMO run's NGSIM file as it is, from extract to report."""
    cfg = tmp_path / "fast.toml"
    cfg.write_text('[extract]\nn_samples = 100\n[infer]\nmethod = "lw"\n[infer.lw]\n'
                   'samples = 300\n[evaluate]\nmodels = "none"\n[report]\ndpi = 40\n')
    run = tmp_path / "run"
    capsys.readouterr()
    assert cli_main(["run", str(sumo_out / sumo.TRAJECTORIES_FILE), "--run", str(run),
                     "--config", str(cfg), "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(run / "report.html")
    bounds = json.loads((run / "sections.json").read_text())["bounds"]
    assert bounds[0][0] == 0.0 and bounds[-1][1] == 1200.0
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert evaluation["heldout"]["model"] is not None and (run / "report.html").exists()
