"""SUMO as a data source: I-80-like on-ramp merge traffic from Eclipse SUMO, as an NGSIM file.

The package's own simulator (:mod:`mergeirl.simulate`) has known policies but is a caricature;
this module runs the traffic simulator researchers use (Eclipse SUMO, ``pip install
'mergeirl[sumo]'``) on a merge network like I-80's and writes its trajectories in the NGSIM
native format, so that every stage reads them as it reads NGSIM (docs/sumo.md):

* The network is built by ``netconvert`` from plain node/edge/connection XML written here:
  ``main_lanes`` main lanes from ``-upstream_ft`` (the stream settles before the recorded
  road starts at 0 ft), the on-ramp (one lane beside the rightmost main lane from
  ``ramp_start_ft``), the acceleration lane from ``acc_start_ft`` (the ramp joins the main
  road, merging is allowed; 480 ft as on I-80, thesis Fig 2.3) to ``acc_end_ft`` (the lane drops: it has no onward connection,
  so its vehicles must have merged), and optionally a downstream bottleneck from
  ``bottleneck_ft`` (a lower speed limit and a median lane fewer).  Positions are feet along
  the road (NGSIM's Local_Y); SUMO's x coordinate is the same distance in metres.
* Demand: each main lane and the ramp get Poisson arrivals whose rate swings over the run
  (one sine period per run with a random phase per lane, amplitude ``flow_variation``) and
  changes every ``demand_step`` s by a random factor (log-normal), so lane flows differ and
  vary in time.
* Drivers: each vehicle's car-following and lane-change parameters are drawn uniformly from
  the ranges of its class (:data:`DRIVER_CLASSES`: calm, normal, aggressive, truck) and given
  to SUMO as the vehicle's own vType, so the parameters file lists exactly what SUMO used.
* Seeds: every numpy draw comes from the user's seed; SUMO runs with ``--seed`` = that seed
  (Krauss drivers' dawdling is SUMO's draw).

SUMO's FCD output (0.1 s steps) is streamed (:func:`read_fcd`) and turned
(:func:`fcd_to_frames`) into the NGSIM frames table of the thesis's data (Ch. 2): feet, ft/s, ft/s^2, Frame_ID per 0.1 s, Global_Time in ms, lanes numbered as I-80
(1 = median lane ... 6 = rightmost main lane, 7 = ramp and acceleration lane), and
Preceding/Following/Space_Headway/Time_Headway from the vehicle ahead/behind in the same
lane and frame (:func:`same_lane_leaders`).
"""

from __future__ import annotations

import io
import math
import os
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd

from mergeirl import __version__
from mergeirl.errors import InputError
from mergeirl.io import _atomic, write_json, write_text
from mergeirl.mdp import DT
from mergeirl.options import OptionError, Options, option
from mergeirl.simulate import FRAME0, LANE_WIDTH, MAIN_LANE, RAMP_LANE, _frames_table, format_ngsim

M_PER_FT = 0.3048
MS_PER_MPH = 0.44704
INSTALL_HINT = ("SUMO is not installed: pip install 'mergeirl[sumo]' (Eclipse SUMO, which brings "
                "sumo and netconvert), or put sumo and netconvert on PATH")
TRAJECTORIES_FILE = "trajectories-sumo.txt"
VEHICLES_FILE = "vehicles-sumo.csv"
SCENARIO_JSON = "sumo.json"
SUMO_DIR = "sumo"  # SUMO's own input files, to rerun or open in sumo-gui
FCD_FILE = "fcd.xml"
MAX_SUMO_SEED = 2**31 - 1
FCD_ATTRIBUTES = ("x", "speed", "acceleration", "lane")  # (and id): all the conversion reads
FEW_STEPS = 600  # SUMO step-log period: one progress line per simulated minute (0.1 s steps)


@dataclass(frozen=True)
class SumoOptions(Options):
    """Settings of ``mergeirl simulate --engine sumo`` (positions in ft along the road)."""

    TABLE = "simulate.sumo"

    minutes: float = option(15.0, gt=0, le=240, metavar="MIN",
                            help="recorded minutes (NGSIM periods are 15)")
    warmup: float = option(60.0, ge=0, metavar="S",
                           help="seconds simulated before recording starts, so the road fills")
    main_lanes: int = option(6, ge=1, le=6, metavar="N",
                             help="main lanes, numbered 7-N..6 from the median (6: I-80)")
    upstream_ft: float = option(1000.0, gt=0, flag="--upstream", metavar="FT",
                                help="main road before y = 0 ft, where the stream settles")
    ramp_start_ft: float = option(-300.0, flag="--ramp-start", metavar="FT",
                                  help="where the on-ramp (lane 7) starts beside lane 6")
    acc_start_ft: float = option(480.0, flag="--acc-start", metavar="FT",
                                 help="acceleration lane start: the ramp joins, merging allowed")
    acc_end_ft: float = option(900.0, flag="--acc-end", metavar="FT",
                               help="acceleration lane end (the lane drops)")
    road_end_ft: float = option(1600.0, gt=0, flag="--road-end", metavar="FT",
                                help="frames are recorded for 0 <= Local_Y < this")
    speed_limit_mph: float = option(65.0, gt=0, flag="--speed-limit", metavar="MPH",
                                    help="main road speed limit")
    ramp_speed_mph: float = option(45.0, gt=0, flag="--ramp-speed", metavar="MPH",
                                   help="ramp speed limit")
    main_flow: float = option(1400.0, gt=0, le=3600, flag="--main-flow", metavar="VEH/H",
                              help="mean demand per main lane")
    ramp_flow: float = option(600.0, ge=0, le=3600, flag="--ramp-flow", metavar="VEH/H",
                              help="mean ramp demand")
    flow_variation: float = option(0.3, ge=0, lt=1, metavar="A",
                                   help="relative swing of every lane's demand over the run")
    demand_step: float = option(60.0, gt=0, metavar="S",
                                help="seconds between changes of the demand rates")
    bottleneck: bool = option(False, help="a downstream bottleneck: lower speed limit and a "
                                          "median lane fewer from --bottleneck-at")
    bottleneck_ft: float = option(1700.0, flag="--bottleneck-at", metavar="FT",
                                  help="where the bottleneck starts (after the acceleration lane)")
    bottleneck_speed_mph: float = option(25.0, gt=0, flag="--bottleneck-speed", metavar="MPH",
                                         help="speed limit in the bottleneck")
    bottleneck_lanes: int | None = option(None, ge=1, metavar="N",
                                          help="main lanes in the bottleneck; unset: one fewer "
                                               "than --main-lanes (at least 1)")
    keep_fcd: bool = option(False, help="keep SUMO's FCD XML (sumo/fcd.xml; large)")

    def check(self) -> None:
        if not -self.upstream_ft < self.ramp_start_ft < self.acc_start_ft:
            raise OptionError("ramp_start_ft", f"must lie between -upstream "
                              f"({-self.upstream_ft:g}) and the acceleration lane start "
                              f"({self.acc_start_ft:g}), got {self.ramp_start_ft:g}")
        if not self.acc_start_ft < self.acc_end_ft:
            raise OptionError("acc_end_ft", f"must be beyond the acceleration lane start "
                              f"({self.acc_start_ft:g}), got {self.acc_end_ft:g}")
        if self.bottleneck and self.bottleneck_ft <= self.acc_end_ft:
            raise OptionError("bottleneck_ft", f"must be beyond the acceleration lane end "
                              f"({self.acc_end_ft:g}), got {self.bottleneck_ft:g}")
        if self.bottleneck_lanes is not None and self.bottleneck_lanes > self.main_lanes:
            raise OptionError("bottleneck_lanes", f"must be at most --main-lanes "
                              f"({self.main_lanes}), got {self.bottleneck_lanes}")

    @property
    def duration(self) -> float:
        """Simulated seconds: the warm-up plus the recorded minutes."""
        return self.warmup + 60.0 * self.minutes

    @property
    def lanes_in_bottleneck(self) -> int:
        if self.bottleneck_lanes is not None:
            return self.bottleneck_lanes
        return max(1, self.main_lanes - 1)

    @property
    def sim_end_ft(self) -> float:
        """Where the network ends: beyond the recorded road (and the bottleneck), so that the
        recorded vehicles do not see the road's end."""
        last = max(self.road_end_ft, self.acc_end_ft,
                   self.bottleneck_ft + 600.0 if self.bottleneck else 0.0)
        return last + 800.0


# ------------------------------------------------------------------------------------------
# drivers


@dataclass(frozen=True)
class DriverClass:
    """A class of drivers: its share of the demand, NGSIM's v_Class (2 auto, 3 truck), SUMO's
    vClass and car-following model, and the range each vType parameter is drawn from
    (uniform; SUMO units: m, s, m/s^2)."""

    name: str
    share: float
    v_class: int
    sumo_vclass: str
    car_follow_model: str
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)


# One class a row: share, NGSIM v_Class, SUMO vClass and car-following model, then the range
# lo:hi each parameter is drawn from (SUMO units: m, s, m/s^2; "-": not the model's).
_CLASS_TABLE = """
class      share v_class vclass    model  length    width   accel   decel   tau     minGap  delta   sigma   speedFactor maxSpeed lcStrategic lcCooperative lcSpeedGain lcKeepRight lcAssertive
calm       0.30  2       passenger IDM    4.2:5.0   1.7:1.9 0.8:1.4 2.5:3.5 1.4:2.0 2.0:3.0 3.5:4.5 -       0.85:0.97   -        0.8:1.2     0.8:1.0       0.3:0.8     0.8:1.5     0.8:1.2
normal     0.45  2       passenger Krauss 4.2:5.2   1.7:1.9 1.5:2.3 3.5:4.5 1.0:1.4 1.5:2.5 -       0.2:0.5 0.95:1.08   -        0.8:1.2     0.6:0.9       0.8:1.5     0.5:1.2     1.0:1.5
aggressive 0.20  2       passenger Krauss 4.0:5.0   1.7:1.9 2.3:3.2 4.0:5.0 0.6:1.0 1.0:1.8 -       0.4:0.7 1.05:1.2    -        1.0:1.5     0.2:0.6       2.0:4.0     0.1:0.5     1.5:3.0
truck      0.05  3       truck     IDM    10.0:16.0 2.4:2.6 0.5:1.0 2.0:3.0 1.6:2.2 2.5:3.5 3.5:4.5 -       0.9:1.0     24:27    0.8:1.2     0.8:1.0       0.1:0.5     1.0:2.0     0.8:1.2
"""


def _driver_classes(table: str) -> tuple[tuple[DriverClass, ...], tuple[str, ...]]:
    head, *rows = (line.split() for line in table.strip().splitlines())
    params = tuple(head[5:])
    out = []
    for r in rows:
        ranges = {p: (float(v.split(":")[0]), float(v.split(":")[1]))
                  for p, v in zip(params, r[5:], strict=True) if v != "-"}
        out.append(DriverClass(r[0], float(r[1]), int(r[2]), r[3], r[4], ranges))
    return tuple(out), params


#: The driver classes (calm, normal, aggressive, truck) and the vType parameters drawn.
DRIVER_CLASSES, PARAM_NAMES = _driver_classes(_CLASS_TABLE)


@dataclass(frozen=True)
class Demand:
    """The drawn demand: one row per vehicle (sorted by depart) and the rates per lane."""

    vehicles: pd.DataFrame  # vehicle, route, depart, depart_lane (NGSIM), sumo_lane, class, params
    rates: dict[str, list[float]]  # "lane 1".."lane 6", "ramp" -> veh/h per demand step


def draw_demand(opts: SumoOptions, rng: np.random.Generator) -> Demand:
    """Arrivals and drivers for every main lane and the ramp (see the module docstring)."""
    T = opts.duration
    n_steps = max(1, math.ceil(T / opts.demand_step))
    t0 = np.arange(n_steps) * opts.demand_step
    t1 = np.minimum(t0 + opts.demand_step, T)
    a = opts.flow_variation
    streams: list[tuple[str, int, int, float]] = []  # name, NGSIM lane, SUMO lane, base veh/h
    for k in range(opts.main_lanes):  # SUMO lane k counts from the rightmost main lane
        streams.append((f"lane {MAIN_LANE - k}", MAIN_LANE - k, k, opts.main_flow))
    if opts.ramp_flow > 0:
        streams.append(("ramp", RAMP_LANE, 0, opts.ramp_flow))
    rates: dict[str, list[float]] = {}
    parts = []
    for name, lane, sumo_lane, base in streams:
        phase = rng.uniform(0.0, 2.0 * math.pi)
        swing = 1.0 + a * np.sin(2.0 * math.pi * (t0 + t1) / (2.0 * T) + phase)
        jitter = np.exp(rng.normal(0.0, a / 3.0, n_steps)) if a > 0 else np.ones(n_steps)
        rate = base * swing * jitter  # veh/h
        rates[name] = np.round(rate, 1).tolist()
        counts = rng.poisson(rate / 3600.0 * (t1 - t0))
        departs = np.concatenate([rng.uniform(lo, hi, c) for lo, hi, c in zip(t0, t1, counts,
                                                                              strict=True)])
        parts.append(pd.DataFrame({"route": "ramp" if name == "ramp" else "main",
                                   "depart": np.round(departs, 1), "depart_lane": lane,
                                   "sumo_lane": sumo_lane}))
    veh = pd.concat(parts, ignore_index=True)
    veh = veh.sort_values(["depart", "route", "sumo_lane"], kind="stable").reset_index(drop=True)
    n = len(veh)
    shares = np.array([c.share for c in DRIVER_CLASSES])
    cls = rng.choice(len(DRIVER_CLASSES), size=n, p=shares / shares.sum())
    veh.insert(0, "vehicle", np.arange(1, n + 1, dtype=np.int64))
    veh["class"] = [DRIVER_CLASSES[c].name for c in cls]
    veh["v_class"] = np.array([DRIVER_CLASSES[c].v_class for c in cls], dtype=np.int64)
    veh["carFollowModel"] = [DRIVER_CLASSES[c].car_follow_model for c in cls]
    u = rng.random((n, len(PARAM_NAMES)))  # one uniform per vehicle and parameter, in order
    for j, p in enumerate(PARAM_NAMES):
        col = np.full(n, np.nan)
        for c, dc in enumerate(DRIVER_CLASSES):
            if p in dc.ranges:
                lo, hi = dc.ranges[p]
                sel = cls == c
                col[sel] = np.round(lo + (hi - lo) * u[sel, j], 3)
        veh[p] = col
    return Demand(vehicles=veh, rates=rates)


# ------------------------------------------------------------------------------------------
# the network


def _m(ft: float) -> str:
    return f"{ft * M_PER_FT:.3f}"


def network_xml(opts: SumoOptions) -> dict[str, str]:
    """The plain-XML network (``nodes``, ``edges``, ``connections``) of ``opts``.

    SUMO lane 0 is the rightmost; lanes sit to the right of an edge's line (y = 0 is the
    median side), 12 ft wide.  Edges: ``main_up`` (to the acceleration lane), ``ramp``
    (beside the rightmost main lane), ``acc`` (main lanes + the acceleration lane as lane 0),
    ``main_down`` and, with a bottleneck, ``bottleneck``.
    """
    n, w = opts.main_lanes, LANE_WIDTH * M_PER_FT
    ramp_y = f"{-n * w:.3f}"  # the ramp's line: the right edge of the main lanes
    main_v = f"{opts.speed_limit_mph * MS_PER_MPH:.3f}"
    nodes = [("in", -opts.upstream_ft, "0"), ("ramp_in", opts.ramp_start_ft, ramp_y),
             ("acc_start", opts.acc_start_ft, "0"), ("acc_end", opts.acc_end_ft, "0")]
    edges = [("main_up", "in", "acc_start", n, main_v, None),
             ("ramp", "ramp_in", "acc_start", 1, f"{opts.ramp_speed_mph * MS_PER_MPH:.3f}",
              f"{_m(opts.ramp_start_ft)},{ramp_y} {_m(opts.acc_start_ft)},{ramp_y}"),
             ("acc", "acc_start", "acc_end", n + 1, main_v, None)]
    cons = [("main_up", k, "acc", k + 1) for k in range(n)] + [("ramp", 0, "acc", 0)]
    cons += [("acc", k + 1, "main_down", k) for k in range(n)]  # acc lane 0 drops
    if opts.bottleneck:
        nb = opts.lanes_in_bottleneck
        nodes += [("bn", opts.bottleneck_ft, "0"), ("out", opts.sim_end_ft, "0")]
        edges += [("main_down", "acc_end", "bn", n, main_v, None),
                  ("bottleneck", "bn", "out", nb,
                   f"{opts.bottleneck_speed_mph * MS_PER_MPH:.3f}", None)]
        # the median lanes end: the right nb lanes go on
        cons += [("main_down", k, "bottleneck", k) for k in range(nb)]
    else:
        nodes += [("out", opts.sim_end_ft, "0")]
        edges += [("main_down", "acc_end", "out", n, main_v, None)]
    nod = "".join(f'    <node id="{i}" x="{_m(x)}" y="{y}" type="priority"/>\n'
                  for i, x, y in nodes)
    edg = "".join(f'    <edge id="{i}" from="{a}" to="{b}" numLanes="{k}" speed="{v}" '
                  f'width="{w:.4f}"' + (f' shape="{s}"' if s else "") + "/>\n"
                  for i, a, b, k, v, s in edges)
    con = "".join(f'    <connection from="{a}" to="{b}" fromLane="{i}" toLane="{j}"/>\n'
                  for a, i, b, j in cons)
    return {"nodes": f"<nodes>\n{nod}</nodes>\n", "edges": f"<edges>\n{edg}</edges>\n",
            "connections": f"<connections>\n{con}</connections>\n"}


def edge_lane_numbers(opts: SumoOptions) -> dict[str, int]:
    """NGSIM lane number of each normal SUMO lane id (``edge_index``): the rightmost main lane
    is 6 whatever the lane count; the ramp and the acceleration lane are 7."""
    n = opts.main_lanes
    out = {"ramp_0": RAMP_LANE, "acc_0": RAMP_LANE}
    for k in range(n):
        out[f"main_up_{k}"] = out[f"acc_{k + 1}"] = out[f"main_down_{k}"] = MAIN_LANE - k
    if opts.bottleneck:
        for k in range(opts.lanes_in_bottleneck):
            out[f"bottleneck_{k}"] = MAIN_LANE - k
    return out


def lane_numbers(net_file: Path | str, opts: SumoOptions) -> dict[str, int]:
    """NGSIM lane number of every lane of the built network, junction-internal lanes
    included: an internal lane carries the number of the lane it leaves from (followed back
    through chains of internal lanes)."""
    out = edge_lane_numbers(opts)
    via: list[tuple[str, str]] = []  # (internal lane, the lane it comes from)
    for c in ET.parse(net_file).getroot().iter("connection"):
        if c.get("via"):
            via.append((str(c.get("via")), f"{c.get('from')}_{c.get('fromLane')}"))
    for _ in range(len(via) + 1):
        changed = False
        for lane, src in via:
            if lane not in out and src in out:
                out[lane] = out[src]
                changed = True
        if not changed:
            break
    return out


def routes_xml(opts: SumoOptions, demand: Demand) -> str:
    """The routes file: one vType per vehicle (its drawn parameters), the two routes and the
    vehicles in depart order."""
    last = "bottleneck" if opts.bottleneck else "main_down"
    lines = ["<routes>", f'    <route id="main" edges="main_up acc main_down'
                         f'{" bottleneck" if last == "bottleneck" else ""}"/>',
             f'    <route id="ramp" edges="ramp acc main_down'
             f'{" bottleneck" if last == "bottleneck" else ""}"/>']
    veh = demand.vehicles
    params = {p: veh[p].to_numpy() for p in PARAM_NAMES}
    vcls = {dc.name: dc.sumo_vclass for dc in DRIVER_CLASSES}
    for i, (v, c, cf) in enumerate(zip(veh["vehicle"], veh["class"], veh["carFollowModel"],
                                       strict=True)):
        attrs = " ".join(f'{p}="{params[p][i]:g}"' for p in PARAM_NAMES
                         if not math.isnan(params[p][i]))
        lines.append(f'    <vType id="t{v}" vClass="{vcls[c]}" carFollowModel="{cf}" '
                     f'laneChangeModel="LC2013" speedDev="0" {attrs}/>')
    for row in veh.itertuples(index=False):
        lines.append(f'    <vehicle id="{row.vehicle}" type="t{row.vehicle}" route="{row.route}" '
                     f'depart="{row.depart:.1f}" departLane="{row.sumo_lane}" '
                     f'departSpeed="max" departPos="base"/>')
    lines.append("</routes>\n")
    return "\n".join(lines)


def sumocfg_xml(seed: int, opts: SumoOptions) -> str:
    """The SUMO configuration: 0.1 s steps, the seed, FCD with acceleration."""
    return f"""<configuration>
    <input>
        <net-file value="net.net.xml"/>
        <route-files value="routes.rou.xml"/>
    </input>
    <time>
        <begin value="0"/>
        <end value="{opts.duration:g}"/>
        <step-length value="{DT:g}"/>
    </time>
    <output>
        <fcd-output value="{FCD_FILE}"/>
        <fcd-output.acceleration value="true"/>
        <fcd-output.attributes value="{",".join(FCD_ATTRIBUTES)}"/>
        <precision value="3"/>
    </output>
    <random_number>
        <seed value="{seed}"/>
    </random_number>
    <report>
        <step-log.period value="{FEW_STEPS}"/>
        <duration-log.statistics value="true"/>
    </report>
</configuration>
"""


# ------------------------------------------------------------------------------------------
# running SUMO


def find_sumo() -> dict[str, Path]:
    """The ``sumo`` and ``netconvert`` executables: the ``eclipse-sumo`` package's, else
    ``$SUMO_HOME/bin``'s, else those on PATH; InputError with the install hint if none."""
    homes = []
    try:
        import sumo as sumo_pkg  # the eclipse-sumo wheel

        homes.append(Path(sumo_pkg.SUMO_HOME))
    except (ImportError, AttributeError):
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(Path(os.environ["SUMO_HOME"]))
    for home in homes:
        found = {t: home / "bin" / t for t in ("sumo", "netconvert")}
        if all(p.is_file() and os.access(p, os.X_OK) for p in found.values()):
            return found
    which = {t: shutil.which(t) for t in ("sumo", "netconvert")}
    if all(which.values()):
        return {t: Path(str(p)) for t, p in which.items()}
    raise InputError(INSTALL_HINT)


def _check_call(cmd: list[str], cwd: Path, what: str) -> str:
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if res.returncode != 0:
        tail = " ".join((res.stderr or res.stdout).strip().splitlines()[-3:])
        raise RuntimeError(f"{what} failed (exit {res.returncode}): {tail}")
    return res.stderr


def run_sumo(sumo: Path, work: Path, duration: float, progress: bool) -> dict[str, Any]:
    """Run ``sumo -c scenario.sumocfg`` in ``work``; with ``progress`` a line per simulated
    minute (SUMO's step log) on stderr.  Returns seconds and the counts of teleports,
    collisions, emergency brakings and warnings in SUMO's log (``sumo.log``)."""
    t0 = time.perf_counter()
    err_path = work / "sumo.log"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([str(sumo), "-c", "scenario.sumocfg"], cwd=work,
                                stdout=subprocess.PIPE, stderr=err, text=True)
        assert proc.stdout is not None
        for line in proc.stdout:  # universal newlines: SUMO's "\r" step log becomes lines
            if progress and line.startswith("Step #"):
                t = float(line[6:].split()[0])
                act = line.split("ACT ")[1].split()[0] if "ACT " in line else "?"
                sys.stderr.write(f"sumo: {t / 60:.1f} of {duration / 60:.1f} simulated min, "
                                 f"{act} vehicles on the road\n")
        rc = proc.wait()
    log = err_path.read_text()
    if rc != 0:
        tail = " ".join(log.strip().splitlines()[-3:])
        raise RuntimeError(f"sumo failed (exit {rc}): {tail}")
    return {"seconds": time.perf_counter() - t0, "teleports": log.count("Teleporting vehicle"),
            "warnings": log.count("Warning:"), "collisions": log.count("collision"),
            "emergency_brakings": log.count("emergency braking")}


# ------------------------------------------------------------------------------------------
# FCD -> NGSIM


@dataclass
class FcdRows:
    """Recorded FCD rows as columns: vehicle id, time (s), x (m), speed (m/s),
    acceleration (m/s^2), NGSIM lane; plus rows skipped on unknown lanes."""

    vehicle: np.ndarray
    time: np.ndarray
    x: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    lane: np.ndarray
    unknown_lane: int = 0


def read_fcd(source: Path | str | IO[bytes], lanes: dict[str, int], *, begin: float = 0.0,
             y_range: tuple[float, float] = (0.0, math.inf),
             vehicle_id: Callable[[str], int] = int,
             on_progress: Callable[[int], None] | None = None) -> FcdRows:
    """Stream SUMO FCD XML and keep the rows at ``time >= begin`` with the front bumper
    (SUMO's x, m) at ``y_range[0] <= x / 0.3048 < y_range[1]`` ft.

    The file is parsed incrementally (each timestep is dropped once read), so its size does
    not bound memory; only the kept rows are, as compact columns.  ``lanes`` gives each SUMO
    lane id its NGSIM number (rows on other lanes are skipped and counted);
    ``vehicle_id`` maps SUMO's id to the NGSIM integer.  ``on_progress(bytes_read)`` is
    called once per timestep when given.
    """
    cols = {k: array("d") for k in ("time", "x", "speed", "accel")}
    vid, ln = array("q"), array("b")
    unknown = 0
    lo_m, hi_m = y_range[0] * M_PER_FT, y_range[1] * M_PER_FT
    eps = 1e-6
    own = not hasattr(source, "read")
    stream: Any = open(source, "rb") if own else source  # type: ignore[arg-type]
    try:
        ctx = ET.iterparse(stream, events=("start", "end"))
        root = None
        t = -math.inf
        keep_t = False
        for ev, el in ctx:
            tag = el.tag
            if ev == "start":
                if root is None:
                    root = el
                elif tag == "timestep":
                    t = float(el.get("time", "nan"))
                    keep_t = t >= begin - eps
                continue
            if tag == "vehicle":
                if not keep_t:
                    continue
                x = float(el.get("x", "nan"))
                if not lo_m <= x < hi_m:
                    continue
                lane = lanes.get(el.get("lane", ""))
                if lane is None:
                    unknown += 1
                    continue
                vid.append(vehicle_id(el.get("id", "")))
                cols["time"].append(t)
                cols["x"].append(x)
                cols["speed"].append(float(el.get("speed", "nan")))
                cols["accel"].append(float(el.get("acceleration", "nan")))
                ln.append(lane)
            elif tag == "timestep":
                if root is not None:
                    root.clear()
                if on_progress is not None:
                    on_progress(stream.tell())
    except ET.ParseError as exc:
        name = getattr(stream, "name", "FCD")
        raise InputError(f"{name}: not SUMO FCD XML ({exc})") from None
    finally:
        if own:
            stream.close()
    return FcdRows(vehicle=np.frombuffer(vid, dtype=np.int64).copy(),
                   time=np.frombuffer(cols["time"]).copy(), x=np.frombuffer(cols["x"]).copy(),
                   speed=np.frombuffer(cols["speed"]).copy(),
                   accel=np.frombuffer(cols["accel"]).copy(),
                   lane=np.frombuffer(ln, dtype=np.int8).astype(np.int64), unknown_lane=unknown)


def _round3(x: np.ndarray) -> np.ndarray:
    return np.rint(x * 1000.0) / 1000.0  # the file's 0.001 grid


def same_lane_leaders(vehicle: np.ndarray, frame: np.ndarray, lane: np.ndarray,
                      y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row of each row's leader and follower (-1: none): the vehicle with the next larger /
    smaller Local_Y in the same lane and frame (ties: by vehicle id)."""
    order = np.lexsort((vehicle, y, lane, frame))
    same = (frame[order][1:] == frame[order][:-1]) & (lane[order][1:] == lane[order][:-1])
    lead = np.full(vehicle.size, -1, dtype=np.int64)
    foll = np.full(vehicle.size, -1, dtype=np.int64)
    lead[order[:-1][same]] = order[1:][same]
    foll[order[1:][same]] = order[:-1][same]
    return lead, foll


def fcd_to_frames(rows: FcdRows, vehicles: pd.DataFrame, *, begin: float = 0.0) -> pd.DataFrame:
    """The NGSIM frames table (columns of :data:`mergeirl.simulate.NGSIM_COLUMNS`) of FCD rows.

    Frame_ID = FRAME0 + (time - begin) / 0.1 s; Local_Y = SUMO x in ft (front bumper, as
    NGSIM's front centre); Local_X the lane centre, 12 ft lanes from the median; v_Vel in
    ft/s, v_Acc in ft/s^2; Preceding/Following the vehicle ahead/behind in the same lane and
    frame among the recorded rows (0: none), Space_Headway their Local_Y difference (ft, front
    to front; 0 without a leader) and Time_Headway = Space_Headway / v_Vel (s; 9999.99 when
    stopped, 0 without a leader), as in NGSIM.  ``vehicles`` (one row per vehicle id 1..N,
    in order) gives v_Length/v_Width (from SUMO's m) and v_Class.
    """
    vid = rows.vehicle
    frame = (np.rint((rows.time - begin) / DT).astype(np.int64) + FRAME0)
    y = _round3(rows.x / M_PER_FT)
    vel = _round3(rows.speed / M_PER_FT)
    acc = _round3(rows.accel / M_PER_FT)
    lane = rows.lane
    lead, foll = same_lane_leaders(vid, frame, lane, y)
    has = lead >= 0
    prec = np.where(has, vid[np.maximum(lead, 0)], 0)
    fol = np.where(foll >= 0, vid[np.maximum(foll, 0)], 0)
    sh = np.where(has, _round3(y[np.maximum(lead, 0)] - y), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        th = np.where(has, np.where(vel > 0, _round3(sh / np.where(vel > 0, vel, 1.0)), 9999.99),
                      0.0)
    table = np.column_stack([vid, frame, LANE_WIDTH * (lane - 0.5), y, vel, acc, lane, prec,
                             fol, sh, th]).astype(np.float64)
    ids = vehicles["vehicle"].to_numpy()
    if ids.size and not np.array_equal(ids, np.arange(1, ids.size + 1)):
        raise ValueError("fcd_to_frames: vehicles must be numbered 1..N in order")
    if vid.size and (vid.min() < 1 or vid.max() > ids.size):
        raise ValueError("fcd_to_frames: FCD names vehicles that the vehicles table lacks")
    veh = {"length": _round3(vehicles["length"].to_numpy(np.float64) / M_PER_FT),
           "width": _round3(vehicles["width"].to_numpy(np.float64) / M_PER_FT)}
    frames = _frames_table(table, veh)
    frames["v_class"] = vehicles["v_class"].to_numpy(np.int64)[frames["vehicle"].to_numpy() - 1]
    return frames


def write_ngsim_chunked(path: Path, frames: pd.DataFrame, chunk: int = 200_000) -> Path:
    """:func:`mergeirl.simulate.format_ngsim` in chunks of rows, written atomically (the
    text of a 15-minute run does not have to be held twice)."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            for i in range(0, max(len(frames), 1), chunk):
                f.write(format_ngsim(frames.iloc[i:i + chunk]))

    return _atomic(path, write)


# ------------------------------------------------------------------------------------------
# the whole run


def _stats(frames: pd.DataFrame, demand: Demand) -> dict[str, Any]:
    lane = frames["lane"].to_numpy()
    lane6 = lane == MAIN_LANE
    ramp_ids = demand.vehicles.loc[demand.vehicles["route"] == "ramp", "vehicle"].to_numpy()
    in6 = frames.loc[lane6, "vehicle"].unique()
    return {"rows": int(len(frames)), "vehicles_recorded": int(frames["vehicle"].nunique()),
            "lane6_rows": int(lane6.sum()), "lane6_vehicles": int(in6.size),
            "lane6_rows_with_leader": int((lane6 & (frames["preceding"].to_numpy() > 0)).sum()),
            "ramp_vehicles_recorded": int(np.isin(frames.loc[lane == RAMP_LANE, "vehicle"]
                                                  .unique(), ramp_ids).sum()),
            "merges_seen": int(np.isin(in6, ramp_ids).sum()),
            "vehicles_departing": int(len(demand.vehicles))}


def simulate_sumo_to_dir(out_dir: Path | str, *, options: SumoOptions | None = None,
                         seed: int = 0, progress: bool = False,
                         **overrides: Any) -> dict[str, Path]:
    """Build the network, draw the demand, run SUMO and convert its FCD; write
    ``trajectories-sumo.txt`` (NGSIM native), ``vehicles-sumo.csv`` (each vehicle's class
    and SUMO parameters), ``sumo.json`` (settings, demand rates, counts, timings) and SUMO's
    input files under ``sumo/`` into ``out_dir``.  Returns the paths by role:
    ``trajectories``, ``vehicles``, ``scenario``, ``sumo_dir``.
    """
    opts = SumoOptions.make({k: int(v) if isinstance(v, np.integer) else v
                             for k, v in overrides.items()}, label=str,
                            base=options or SumoOptions())
    if not 0 <= seed <= MAX_SUMO_SEED:
        raise InputError(f"seed: must be between 0 and {MAX_SUMO_SEED} for SUMO, got {seed}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    tools = find_sumo()
    work = out / SUMO_DIR
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    demand = draw_demand(opts, rng)
    for name, text in network_xml(opts).items():
        (work / {"nodes": "nodes.nod.xml", "edges": "edges.edg.xml",
                 "connections": "connections.con.xml"}[name]).write_text(text)
    t0 = time.perf_counter()
    _check_call([str(tools["netconvert"]), "--node-files", "nodes.nod.xml", "--edge-files",
                 "edges.edg.xml", "--connection-files", "connections.con.xml",
                 "--output-file", "net.net.xml", "--offset.disable-normalization", "true",
                 "--no-turnarounds", "true"], work, "netconvert")
    netconvert_s = time.perf_counter() - t0
    (work / "routes.rou.xml").write_text(routes_xml(opts, demand))
    (work / "scenario.sumocfg").write_text(sumocfg_xml(seed, opts))
    ran = run_sumo(tools["sumo"], work, opts.duration, progress)

    t0 = time.perf_counter()
    fcd = work / FCD_FILE
    size = fcd.stat().st_size
    from tqdm import tqdm

    with tqdm(total=size, unit="B", unit_scale=True, desc="fcd -> ngsim", file=sys.stderr,
              disable=not progress) as bar:
        def tick(pos: int) -> None:
            bar.update(pos - bar.n)

        rows = read_fcd(fcd, lane_numbers(work / "net.net.xml", opts), begin=opts.warmup,
                        y_range=(0.0, opts.road_end_ft), on_progress=tick)
    frames = fcd_to_frames(rows, demand.vehicles, begin=opts.warmup)
    paths = {"trajectories": write_ngsim_chunked(out / TRAJECTORIES_FILE, frames)}
    convert_s = time.perf_counter() - t0
    if not opts.keep_fcd:
        fcd.unlink()
    buf = io.StringIO()
    demand.vehicles.drop(columns=["sumo_lane"]).to_csv(buf, index=False, float_format="%.6g")
    paths["vehicles"] = write_text(out / VEHICLES_FILE, buf.getvalue())
    stats = {**_stats(frames, demand), "unknown_lane_rows": rows.unknown_lane,
             "teleports": ran["teleports"], "collisions": ran["collisions"],
             "emergency_brakings": ran["emergency_brakings"], "sumo_warnings": ran["warnings"],
             "fcd_bytes": size, "netconvert_seconds": round(netconvert_s, 3),
             "sumo_seconds": round(ran["seconds"], 3), "convert_seconds": round(convert_s, 3)}
    paths["scenario"] = write_json(out / SCENARIO_JSON, {
        "engine": "sumo", "mergeirl_version": __version__, "sumo_version": _sumo_version(tools),
        "seed": seed, "sumo_seed": seed, "options": opts.to_dict(),
        "network": {"main_lanes": opts.main_lanes, "lane_numbers": "1 = median ... 6 = "
                    "rightmost main lane, 7 = ramp and acceleration lane",
                    "upstream_ft": -opts.upstream_ft, "ramp_start_ft": opts.ramp_start_ft,
                    "acc_start_ft": opts.acc_start_ft, "acc_end_ft": opts.acc_end_ft,
                    "road_end_ft": opts.road_end_ft, "sim_end_ft": opts.sim_end_ft,
                    "bottleneck": ({"at_ft": opts.bottleneck_ft,
                                    "speed_mph": opts.bottleneck_speed_mph,
                                    "lanes": opts.lanes_in_bottleneck}
                                   if opts.bottleneck else None)},
        "driver_classes": [{"name": c.name, "share": c.share, "v_class": c.v_class,
                            "car_follow_model": c.car_follow_model,
                            "ranges": {k: list(v) for k, v in c.ranges.items()}}
                           for c in DRIVER_CLASSES],
        "demand": {"step_s": opts.demand_step, "veh_per_h": demand.rates},
        "stats": stats,
        "files": {"trajectories": TRAJECTORIES_FILE, "vehicles": VEHICLES_FILE,
                  "sumo": SUMO_DIR}})
    paths["sumo_dir"] = work
    return paths


def _sumo_version(tools: dict[str, Path]) -> str | None:
    try:
        res = subprocess.run([str(tools["sumo"]), "--version"], capture_output=True, text=True,
                             timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    first = res.stdout.strip().splitlines()[:1]
    return first[0].replace("Eclipse SUMO sumo ", "") if first else None

