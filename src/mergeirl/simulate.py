"""Synthetic NGSIM-format traffic with known per-section rewards and policies (ground truth).

The road is lane 6 of an I-80-like freeway with an on-ramp, lane 7.  Frames are 0.1 s apart;
cars are recorded while y < 1600 ft and simulated (unrecorded) on to 2400 ft.

* Lane-6 ("mainline") cars enter at y = 0 ft once the previous car is a random gap ahead,
  at the mean speed of the stream near the entry (pulled a little toward the desired speed).
  A share of them are platoon heads: they wait for a gap of more than FREE_GAP = 250 ft and
  enter at the desired speed.
* Car A: every lane-6 car with a leader within FREE_GAP draws its action from the true
  policy of the section holding its position, ``a ~ pi_m(. | s)`` with s the discrete
  state of (gap, relvel), and its acceleration uniformly within that action's interval (on
  the 0.001 ft/s^2 grid the file is written with).  Positions outside the sections use the
  nearest section's policy.  Behaviour changes over a stretch of road, not at one foot:
  within ``transition_ft / 2`` (default 5 ft) of a section bound the policy is a linear
  blend of the two sections' policies, half and half at the bound (truth.json's bounds).
* Free cars: a lane-6 car with no leader within FREE_GAP (a platoon head; written with
  Preceding 0) and the unrecorded cars beyond 1600 ft drive by the Intelligent Driver Model
  toward a smoothly varying desired speed (25-55 ft/s, knots 120 s apart, plus a personal
  offset).  They anchor the stream's speed: a driver that sees only gap and relvel cannot,
  and long chains of such drivers are string-unstable.
* Lane-7 ramp cars enter at y = 0 in lane 7, drive by IDM toward the speed of the lane-6
  car beside them and, from a point drawn in [480, 880] ft, merge into lane 6 as soon as the
  gap there is at least 8 ft ahead and behind (waiting at the ramp's end, 905 ft, if
  need be).  The lane-6 car behind a merging car gets it as its new leader, so its gap drops
  and its relvel jumps, as on I-80.  After merging ramp cars are lane-6 cars.

True model (docs/design.md "Model", thesis Ch. 4): section m has a reward ``R_m[s, :]`` on the
simplex built from a car-following preference (:func:`desired_accel`, :func:`true_reward`),
a rationality ``c_m``, ``Q_m`` the optimal Q of (T, R_m, gamma = 0.99) with T the sampled
transition model from uniform-in-cell starts (Fig 2.5), and ``pi_m = softmax(c_m Q_m)``.
The default sections' styles are pre-merge normal following (g* = 60 ft), a courteous merge
section that opens gaps and brakes readily (g* = 90 ft) and a post-merge section that closes
up and accelerates readily (g* = 40 ft); other section counts interpolate these by section
index.

Exactness: every position, speed and acceleration is kept on the 0.001 grid the file holds
(the double nearest to k/1000), and the state a car acts on is computed from exactly the
numbers an extractor reads back: ``gap = Space_Headway - leader's v_Length`` with
``Space_Headway = round(leader y - own y, 3)``, ``relvel = own v_Vel - leader's v_Vel``;
``action_of(v_Acc)`` is the action drawn.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np
import pandas as pd
from tqdm import tqdm

from mergeirl import solve
from mergeirl.dynamics import DEFAULT_SAMPLES, kinematic_step_scalar, transition_model
from mergeirl.errors import InputError
from mergeirl.io import write_bytes, write_json, write_parquet
from mergeirl.mdp import DT, GAMMA
from mergeirl.options import OptionError, Options, option
from mergeirl.statespace import StateSpace

NGSIM_COLUMNS = ("vehicle", "frame", "total_frames", "global_time", "local_x", "local_y",
                 "global_x", "global_y", "length", "width", "v_class", "vel", "acc", "lane",
                 "preceding", "following", "space_headway", "time_headway")
INT_COLUMNS = ("vehicle", "frame", "total_frames", "global_time", "v_class", "lane", "preceding",
               "following")
CAR_A_COLUMNS = ("vehicle", "frame", "y", "state", "action", "section")

TRAJECTORIES_FILE = "trajectories-sim.txt"
TRUTH_JSON = "truth.json"
TRUTH_FRAMES = "truth_frames.parquet"

DEFAULT_SECTIONS = (0.0, 440.0, 840.0, 1200.0)  # thesis Table 3.2
MAIN_LANE, RAMP_LANE = 6, 7
LANE_WIDTH = 12.0  # ft; lane k's centre is at Local_X = 12 (k - 0.5)
ROAD_END = 1600.0  # ft; cars are recorded while y < ROAD_END
SIM_END = 2400.0  # ft; cars are simulated (unrecorded beyond ROAD_END) until here
MERGE_ZONE = (480.0, 900.0)  # ft; thesis Fig 2.3: merging is legal from about 481 ft
MERGE_POINT_MAX = 880.0  # ft; merge points are drawn in [MERGE_ZONE[0], MERGE_POINT_MAX]
RAMP_END = 905.0  # ft; the ramp lane ends here (ramp cars stop short of it, by IDM's s0)
MIN_MERGE_GAP = 8.0  # ft, ahead and behind, for a merge
RAMP_ROOM = 30.0  # ft a ramp car needs behind the previous one to enter lane 7
RAMP_SHARE = 0.2  # share of the lane-6 vehicles that come from the ramp
HEAD_SHARE = 0.15  # share of mainline cars entering as platoon heads
FREE_GAP = 250.0  # ft; a lane-6 car with no leader within this gap is free (a platoon head)
KNOT_SPACING = 120.0  # s between the desired speed's knots
ENTRY_WINDOW = 300.0  # ft; entering cars take the mean speed of the lane-6 cars below this
ENTRY_PULL = 0.15  # weight of the desired speed in an entering car's speed
ENTRY_SPEED = (5.0, 65.0)  # ft/s, clip of a mainline car's entry speed
FRAME0 = 1
GLOBAL_TIME0 = 1113433135300  # ms; I-80 4:00 pm data start, for a plausible clock
GLOBAL_ORIGIN = (6042000.0, 2133000.0)  # ft, state-plane-like offsets
GLOBAL_ANGLE = 0.35  # rad, road direction in the global frame
IDM = (3.0, 5.0, 10.0, 1.2)  # max accel (ft/s^2), comfortable braking (ft/s^2), s0 (ft), T (s)

# true reward: a*(s) = k (v*(gap) - relvel) + safety brake, see desired_accel
GAP_DEADBAND = 25.0  # ft around g* where the desired closing speed is zero
V_OPEN = 8.0  # ft/s, fastest desired opening speed
V_CLOSE = 15.0  # ft/s, fastest desired closing speed
SAFE_GAP = 30.0  # ft: below this gap the reward prefers braking
SAFE_BRAKE = 10.0  # ft/s^2 of extra braking at gap 0
SAFE_OPENING = 0.3  # share of the safety brake while the gap is opening (relvel < 0)
SIGMA = 3.5  # ft/s^2, width of the reward's preference around a*
R_MAX = 0.35  # the largest reward of every state (rows on the simplex)
VI_EPS = 1e-6  # value iteration stopping eps when no exact solver is there (thesis: 0.1)

CHUNK_FRAMES = 4000  # frames per compiled call (bounds the output buffers)


@dataclass(frozen=True)
class TaskStyle:
    """A section's driving style (see :func:`desired_accel`).

    ``gap_target`` g* (ft) and ``tau`` (s) set the desired closing speed at a gap;
    ``k_brake``/``k_accel`` (1/s) how hard the driver corrects a closing speed above or
    below it; ``c`` is the rationality of the softmax policy.
    """

    name: str
    gap_target: float
    tau: float
    k_brake: float
    k_accel: float
    c: float


PRE_MERGE = TaskStyle("pre-merge: normal following", 60.0, 12.0, 0.8, 0.5, 12.0)
MERGE = TaskStyle("merge: courteous, opens gaps and brakes readily", 90.0, 12.0, 1.2, 0.3, 10.0)
POST_MERGE = TaskStyle("post-merge: closes up and accelerates readily", 40.0, 10.0, 0.5, 0.9, 14.0)
SINGLE = PRE_MERGE
STYLE_FIELDS = ("gap_target", "tau", "k_brake", "k_accel", "c")

TRUTHS = ("myopic", "planning")
# The planning truth's reward (:func:`planning_reward`): scales of the gap and relvel terms,
# the penalty for closing in on a leader within SAFE_GAP, and the action scale of the
# comfort cost.
PLAN_GAP_SCALE = 50.0  # ft
PLAN_RELVEL_SCALE = 15.0  # ft/s
PLAN_UNSAFE = 20.0  # reward units at gap 0 while closing
PLAN_ACCEL_SCALE = 9.0  # ft/s^2


@dataclass(frozen=True)
class PlanningStyle:
    """A section's preferences under the planning truth (see :func:`planning_reward`).

    ``gap_target`` g* (ft) and ``tau`` (s) set the preferred relvel at a gap, ``(gap -
    g*) / tau`` (clipped to [-V_OPEN, V_CLOSE]); ``w_gap`` and ``w_relvel`` weigh being off
    g* and off that relvel; ``comfort`` is the cost of hard accelerations and brakes;
    ``c`` the rationality of ``softmax(c Q*)``.
    """

    name: str
    gap_target: float
    tau: float
    w_gap: float
    w_relvel: float
    comfort: float
    c: float


# (weights tuned so that the traffic stays stable: negative gaps and stopped cars about as
# rare as under the myopic truth; the policies' entropy is close to the myopic truth's)
PLAN_PRE_MERGE = PlanningStyle("pre-merge: normal following", 60.0, 12.0, 0.5, 2.0, 12.0, 0.3)
PLAN_MERGE = PlanningStyle("merge: courteous, keeps a long gap, brakes readily",
                           90.0, 12.0, 0.5, 1.4, 4.8, 0.25)
PLAN_POST_MERGE = PlanningStyle("post-merge: closes up, holds relvel near its target",
                                40.0, 8.0, 0.35, 3.0, 18.0, 0.35)
PLAN_FIELDS = ("gap_target", "tau", "w_gap", "w_relvel", "comfort", "c")


@dataclass(frozen=True)
class Simulation:
    """Simulated traffic: the NGSIM frames table, the ground truth and car A's true labels.

    ``car_a`` has one row per lane-6 frame with a leader present: vehicle, frame, y, the
    state and action the car acted on, and the section whose policy it used.
    """

    frames: pd.DataFrame
    truth: dict[str, Any]
    car_a: pd.DataFrame
    stats: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------
# sections and the true model


def check_sections(sections: Sequence[float]) -> np.ndarray:
    """Section edges as a float array: at least 2 finite, strictly increasing numbers."""
    try:
        edges = np.asarray([float(x) for x in sections], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"sections: not a list of numbers: {sections!r}") from None
    if edges.size < 2:
        raise InputError(f"sections: need at least 2 numbers, got {edges.tolist()}")
    if not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
        raise InputError(f"sections: must be finite and strictly increasing, got {edges.tolist()}")
    return edges


def parse_sections(text: str) -> np.ndarray:
    """``"0,440,840,1200"`` -> section edges (see :func:`check_sections`)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"sections: not a comma-separated list of numbers: {text!r}") from None
    return check_sections(values)


@dataclass(frozen=True)
class SimulateOptions(Options):
    """The simulator's settings (``mergeirl simulate``; :func:`simulate`'s keywords)."""

    TABLE = "simulate"

    seed: int = option(0, ge=0, help="seed of every random draw")
    engine: str = option("own", choices=("own", "sumo"),
                         help="own: this package's simulator with known rewards; sumo: Eclipse "
                              "SUMO merge traffic (needs mergeirl[sumo]; see docs/sumo.md)")
    n_vehicles: int = option(1500, ge=2, flag="--vehicles", metavar="N",
                             help="vehicles that drive in lane 6, merged ramp cars included "
                                  "(the default is about the thesis's data)")
    sections: str = option(",".join(f"{v:g}" for v in DEFAULT_SECTIONS), metavar="Y0,Y1,...",
                           help="section edges in ft, increasing")
    single_policy: bool = option(False, help="one reward and policy for the whole road")
    transition_ft: float = option(10.0, ge=0, flag="--transition", metavar="FT",
                                  help="stretch of road (ft) around each section bound over which "
                                       "car A's policy blends into the next section's (the bounds "
                                       "are its midpoints; 0: a step)")
    statespace: str = option("thesis", metavar="NAME|FILE.toml",
                             help="state space: thesis, fine, or a TOML file of bin edges")
    truth: str = option("myopic", choices=TRUTHS,
                        help="the true rewards: myopic (every state's best reward equal, so "
                             "V* is flat and the policy is softmax(c R)) or planning "
                             "(state-dependent rewards and a comfort cost: V* varies and the "
                             "look-ahead shapes the policy)")

    def check(self) -> None:
        try:
            parse_sections(self.sections)
        except InputError as exc:
            raise OptionError("sections", str(exc).split(": ", 1)[-1]) from None

    def edges(self) -> np.ndarray:
        """The section edges (ft) of ``sections``."""
        return parse_sections(self.sections)


def section_styles(n_sections: int, truth: str = "myopic") -> list[Any]:
    """One style per section: pre-merge, merge, post-merge for 3; interpolated along the road
    (by section index) for other counts, so neighbouring sections always differ.
    ``truth="planning"`` gives :class:`PlanningStyle` s, else :class:`TaskStyle` s."""
    if truth not in TRUTHS:
        raise InputError(f"truth: must be one of {', '.join(TRUTHS)}, got {truth!r}")
    planning = truth == "planning"
    if n_sections == 1:
        return [PLAN_PRE_MERGE if planning else SINGLE]
    anchors = (PLAN_PRE_MERGE, PLAN_MERGE, PLAN_POST_MERGE) if planning else (
        PRE_MERGE, MERGE, POST_MERGE)
    style_fields = PLAN_FIELDS if planning else STYLE_FIELDS
    out = []
    for m in range(n_sections):
        t = 2.0 * m / (n_sections - 1)  # 0 .. 2 over the anchors
        i = min(int(t), 1)
        w = t - i
        a, b = anchors[i], anchors[i + 1]
        name = a.name if w == 0 else (b.name if w == 1 else f"{1 - w:.2f} {a.name} + {w:.2f} {b.name}")
        out.append(type(a)(name, *((1 - w) * getattr(a, f) + w * getattr(b, f)
                                   for f in style_fields)))
    return out


def desired_accel(ss: StateSpace, style: TaskStyle) -> np.ndarray:
    """Desired acceleration a*(s) (ft/s^2) at each state's cell centre.

    The driver steers relvel toward a desired closing speed that grows with the gap,
    ``v* = clip(dz(gap - g*) / tau, -V_OPEN, V_CLOSE)`` with ``dz`` a dead zone of
    GAP_DEADBAND ft (no correction near g*), as ``a* = k (v* - relvel)`` with ``k = k_accel``
    when falling behind and ``k_brake`` when closing too fast, plus a safety brake
    ``-SAFE_BRAKE max(0, 1 - gap / SAFE_GAP)`` (a share SAFE_OPENING of it when relvel < 0).
    Clipped to the outer action centres.
    """
    gap_c, relvel_c = ss.state_center(np.arange(ss.n_states))
    off = gap_c - style.gap_target
    off = np.sign(off) * np.maximum(np.abs(off) - GAP_DEADBAND, 0.0)
    v_star = np.clip(off / style.tau, -V_OPEN, V_CLOSE)
    err = v_star - relvel_c  # > 0: the car is slower than it wants relative to its leader
    a_star = np.where(err > 0, style.k_accel, style.k_brake) * err
    safety = SAFE_BRAKE * np.clip(1.0 - gap_c / SAFE_GAP, 0.0, None)
    a_star -= np.where(relvel_c >= 0, 1.0, SAFE_OPENING) * safety
    centres = ss.action_center(np.arange(ss.n_actions))
    return np.clip(a_star, centres[0], centres[-1])


def true_reward(ss: StateSpace, style: TaskStyle) -> np.ndarray:
    """R[s, :] on the simplex: an affine map ``alpha_s p_s + beta_s`` of the preference
    ``p_s(a) = exp(-(action centre_a - a*(s))^2 / SIGMA^2)`` scaled so that every row sums to
    1 and has the same maximum ``R_MAX`` (lower where an action set cannot reach it).

    The shared maximum makes the optimal values flat (V* = R_MAX / (1 - gamma) in every
    state, whatever T), so Q* = R + const and the policy softmax(c Q*) is softmax(c R):
    drivers are myopic in this world, and the future term of Q cannot add incentives
    that make the traffic unstable.
    """
    centres = ss.action_center(np.arange(ss.n_actions))
    p = np.exp(-((centres[None, :] - desired_accel(ss, style)[:, None]) ** 2) / SIGMA**2)
    top, total = p.max(axis=1), p.sum(axis=1)
    A = ss.n_actions
    # beta >= 0 needs r_max <= top / total in every state (binds only for unusual action sets)
    r_max = min(R_MAX, float(np.min(top / total)))
    if r_max <= 1.0 / A:
        raise ValueError(f"true_reward: no shared maximum above 1/A for {A} actions")
    alpha = (A * r_max - 1.0) / (A * top - total)
    beta = r_max - alpha * top
    R = alpha[:, None] * p + beta[:, None]
    return R / R.sum(axis=1, keepdims=True)  # exact sums; the change is at rounding level


def planning_reward(ss: StateSpace, style: PlanningStyle) -> np.ndarray:
    """The planning truth's R[s, a] = r(s) - comfort (a / PLAN_ACCEL_SCALE)^2 at the cell
    and action centres, with

    ``r(s) = -w_gap ((gap - g*) / PLAN_GAP_SCALE)^2 - w_relvel ((relvel - v*) /
    PLAN_RELVEL_SCALE)^2 - PLAN_UNSAFE max(0, 1 - gap / SAFE_GAP) [relvel >= 0]``,
    ``v* = clip((gap - g*) / tau, -V_OPEN, V_CLOSE)``.

    The state term says where a driver wants to be, not what to do: the only action term
    is the comfort cost, so the policy ``softmax(c Q*)`` gets its shape from the look-ahead
    ``gamma T V*`` (``softmax(c R)`` is nearly uniform), V* varies across states and the
    sections' g* separate their policies through the future.
    """
    gap_c, relvel_c = ss.state_center(np.arange(ss.n_states))
    off = gap_c - style.gap_target
    v_star = np.clip(np.sign(off) * np.maximum(np.abs(off) - GAP_DEADBAND, 0.0) / style.tau,
                     -V_OPEN, V_CLOSE)
    r = (-style.w_gap * (off / PLAN_GAP_SCALE) ** 2
         - style.w_relvel * ((relvel_c - v_star) / PLAN_RELVEL_SCALE) ** 2
         - PLAN_UNSAFE * np.clip(1.0 - gap_c / SAFE_GAP, 0.0, None) * (relvel_c >= 0))
    accel = ss.action_center(np.arange(ss.n_actions))
    return r[:, None] - style.comfort * (accel[None, :] / PLAN_ACCEL_SCALE) ** 2


def true_model(ss: StateSpace, styles: Sequence[Any], *, seed: int = 0,
               gamma: float = GAMMA) -> dict[str, Any]:
    """Rewards, c, Q and policies per section: ``pi_m = softmax(c_m Q*(T, R_m, gamma))``.

    T is :func:`transition_model` from uniform-in-cell starts (no observed points) with
    ``seed``.  Q* comes from ``solve.q_exact`` (exact policy iteration) where it exists, else
    from ``solve.value_iteration`` with a fine tolerance (``VI_EPS``).
    """
    T = transition_model(ss, np.empty(0), np.empty(0), n_samples=DEFAULT_SAMPLES, seed=seed, dt=DT)
    rewards = np.stack([planning_reward(ss, st) if isinstance(st, PlanningStyle)
                        else true_reward(ss, st) for st in styles])
    c = np.array([st.c for st in styles], dtype=np.float64)
    q_exact = getattr(solve, "q_exact", None)
    if q_exact is not None:
        Q = np.stack([np.asarray(q_exact(T, R, gamma)) for R in rewards])
        solver = "solve.q_exact"
    else:
        Q = np.stack([solve.value_iteration(T, R, gamma, eps=VI_EPS)[1] for R in rewards])
        solver = f"solve.value_iteration(eps={VI_EPS})"
    policies = np.stack([solve.softmax_policy(Q[m], c[m]) for m in range(len(styles))])
    return {"T": T, "rewards": rewards, "c": c, "Q": Q, "policies": policies, "solver": solver}


# ----------------------------------------------------------------------------------------
# the traffic (compiled; one call runs up to CHUNK_FRAMES frames)

# layout of the float parameter vector handed to the kernel
_P_NAMES = ("dt", "road_end", "sim_end", "free_gap", "ramp_end", "min_merge_gap", "ramp_room",
            "entry_window", "entry_pull", "entry_vmin", "entry_vmax", "knot_spacing",
            "lane_width", "idm_a", "idm_b", "idm_s0", "idm_T")
# counters (int64 vector, kept between calls)
(_C_FRAME, _C_NEXT_ID, _C_MAIN, _C_RAMP, _C_N6, _C_N7, _C_EXITED, _C_STOPPED, _C_MERGES,
 _C_POOL, _C_DONE) = range(11)
_ROW_COLS = 11  # vehicle, frame, local_x, local_y, vel, acc, lane, preceding, following, sh, th


@numba.njit(cache=True, nogil=True)
def _round3(x: float) -> float:
    """The double nearest to k/1000, k = rint(1000 x): what "%.3f" writes and a reader reads."""
    return np.rint(x * 1000.0) / 1000.0


@numba.njit(cache=True, nogil=True)
def _n_le(edges: np.ndarray, x: float) -> int:
    """Number of (ascending) edges <= x: ``np.searchsorted(edges, x, side="right")``."""
    k = 0
    for e in edges:
        if e <= x:
            k += 1
        else:
            break
    return k


@numba.njit(cache=True, nogil=True)
def _desired_speed(knots: np.ndarray, t: float, spacing: float) -> float:
    """Cosine interpolation between knots ``spacing`` s apart: smooth and slowly varying."""
    x = t / spacing
    i = min(int(x), knots.size - 2)
    w = min(max(x - i, 0.0), 1.0)
    w = 0.5 - 0.5 * math.cos(math.pi * w)
    return (1.0 - w) * knots[i] + w * knots[i + 1]


@numba.njit(cache=True, nogil=True)
def _idm(v: float, gap: float, dv: float, v0: float, p: np.ndarray) -> float:
    """Intelligent Driver Model acceleration (ft/s^2) on the 0.001 grid; ``gap`` may be inf."""
    a_max, b, s0, headway = p[13], p[14], p[15], p[16]
    s_star = s0 + max(v * headway + v * dv / (2.0 * math.sqrt(a_max * b)), 0.0)
    interaction = 0.0 if gap == np.inf else (s_star / max(gap, 1.0)) ** 2
    a = a_max * (1.0 - (v / max(v0, 1.0)) ** 4 - interaction)
    return _round3(min(max(a, -11.2), a_max))


@numba.njit(cache=True, nogil=True)
def _run_frames(p, C, knots, y, v, length, x_off, v_off, lane, free, merge_y, merge_frame,
                speed_off, ord6, ord7, entry_gap, is_head, entry_dv, head_dv, release,
                ramp_merge_y, ramp_speed_off, ramp_dv, cdf, inner, half, lo_k, hi_k, gap_edges,
                relvel_edges, pool, acc, rows, car_a, max_frames):  # type: ignore[no-untyped-def]
    """Run frames until done, ``max_frames`` frames, or the uniforms in ``pool`` or the
    output buffers could run short.  Returns (rows written, car-A rows written).

    Within ``half`` ft of an inner section bound car A's policy is a blend of the two
    sections' policies, the neighbour's weight rising linearly from 0 at ``half`` ft away
    to 1/2 at the bound (``transition_ft = 2 half``); ``half = 0``: no blend."""
    dt, road_end, sim_end, free_gap = p[0], p[1], p[2], p[3]
    ramp_end, min_gap, ramp_room = p[4], p[5], p[6]
    n_main, n_ramp = entry_gap.size, release.size
    n_rel = relvel_edges.size + 1
    n_act = lo_k.size
    nr = 0
    na = 0
    for _ in range(max_frames):
        n6, n7 = C[_C_N6], C[_C_N7]
        if (C[_C_MAIN] == n_main and C[_C_RAMP] == n_ramp and n6 == 0 and n7 == 0):
            C[_C_DONE] = 1
            break
        if C[_C_POOL] + 2 * (n6 + 2) > pool.size or nr + n6 + n7 + 2 > rows.shape[0]:
            break
        frame = C[_C_FRAME]
        t = (frame - 1) * dt
        v_des = _desired_speed(knots, t, p[11])

        # entries ------------------------------------------------------------------------
        k = C[_C_MAIN]
        if k < n_main:
            rear = ord6[n6 - 1] if n6 > 0 else -1
            room = y[rear] - length[rear] if rear >= 0 else np.inf
            if room >= entry_gap[k]:
                if rear < 0 or is_head[k]:
                    ve = v_des + head_dv[k]
                else:
                    # the stream's speed near the entry, pulled toward the desired speed:
                    # copying the rear car, which is often still closing its entry gap,
                    # would ratchet speeds up
                    tot = 0.0
                    cnt = 0
                    for q in range(n6):
                        if y[ord6[q]] < p[7]:
                            tot += v[ord6[q]]
                            cnt += 1
                    v_stream = tot / cnt if cnt > 0 else v[rear]
                    ve = (1.0 - p[8]) * v_stream + p[8] * v_des + entry_dv[k]
                i = C[_C_NEXT_ID]
                C[_C_NEXT_ID] += 1
                y[i] = 0.0
                v[i] = _round3(min(max(ve, p[9]), p[10]))
                lane[i] = 6
                ord6[n6] = i
                n6 += 1
                C[_C_MAIN] += 1
        j = C[_C_RAMP]
        if j < n_ramp and release[j] < C[_C_MAIN]:
            rear = ord7[n7 - 1] if n7 > 0 else -1
            room = y[rear] - length[rear] if rear >= 0 else np.inf
            if room >= ramp_room:
                v6 = v[ord6[n6 - 1]] if n6 > 0 else v_des
                i = C[_C_NEXT_ID]
                C[_C_NEXT_ID] += 1
                y[i] = 0.0
                v[i] = _round3(min(max(v6 - ramp_dv[j], 10.0), p[10]))
                lane[i] = 7
                merge_y[i] = ramp_merge_y[j]
                speed_off[i] = ramp_speed_off[j]
                ord7[n7] = i
                n7 += 1
                C[_C_RAMP] += 1

        # lane 6: policy or IDM ----------------------------------------------------------
        pu = C[_C_POOL]
        for q in range(n6):
            i = ord6[q]
            if q == 0:
                gap = np.inf
                dv = 0.0
            else:
                ld = ord6[q - 1]
                # exactly the numbers an extractor reads back from the file
                gap = _round3(y[ld] - y[i]) - length[ld]
                dv = v[i] - v[ld]
            is_free = y[i] >= road_end or gap > free_gap
            free[i] = is_free
            if is_free:
                acc[i] = _idm(v[i], gap, dv, v_des + v_off[i], p)
                continue
            s = _n_le(gap_edges, gap) * n_rel + (n_rel - 1 - _n_le(relvel_edges, dv))
            m = _n_le(inner, y[i])
            o = m  # the neighbouring section blended in, with weight t
            t = 0.0
            if half > 0.0:
                if m < inner.size and y[i] > inner[m] - half:
                    o = m + 1
                    t = (y[i] - (inner[m] - half)) / (2.0 * half)
                elif m > 0 and y[i] < inner[m - 1] + half:
                    o = m - 1
                    t = (inner[m - 1] + half - y[i]) / (2.0 * half)
            u = pool[pu]
            a = 0
            # the blend's cdf; t = 0 gives cdf[m] exactly, so no blend is the old draw
            while a < n_act - 1 and (1.0 - t) * cdf[m, s, a] + t * cdf[o, s, a] <= u:
                a += 1
            span = hi_k[a] - lo_k[a]
            acc[i] = (lo_k[a] + min(int(pool[pu + 1] * span), span - 1)) / 1000.0
            pu += 2
            if y[ord6[q - 1]] < road_end:  # the leader is in the file in this frame
                car_a[na, 0] = i + 1
                car_a[na, 1] = frame
                car_a[na, 2] = y[i]
                car_a[na, 3] = s
                car_a[na, 4] = a
                car_a[na, 5] = m
                na += 1
        C[_C_POOL] = pu

        # lane 7: IDM toward the lane-6 speed beside, behind the ramp leader or its end ----
        for q in range(n7):
            i = ord7[q]
            v_side = v[i]
            for r in range(n6):  # the nearest lane-6 car level with or ahead of i
                if y[ord6[r]] >= y[i]:
                    v_side = v[ord6[r]]
                else:
                    break
            gap = ramp_end - y[i]
            dv = v[i]
            if q > 0:
                ld = ord7[q - 1]
                g7 = y[ld] - length[ld] - y[i]
                if g7 < gap:
                    gap = g7
                    dv = v[i] - v[ld]
            acc[i] = _idm(v[i], gap, dv, max(v_side + speed_off[i], 5.0), p)

        # record ---------------------------------------------------------------------------
        for ln in (6, 7):
            order = ord6 if ln == 6 else ord7
            n = n6 if ln == 6 else n7
            for q in range(n):
                i = order[q]
                if y[i] >= road_end:
                    continue
                prec = 0
                sh = 0.0
                if q > 0 and y[order[q - 1]] < road_end and not (ln == 6 and free[i]):
                    prec = order[q - 1] + 1
                    sh = _round3(y[order[q - 1]] - y[i])
                foll = 0
                if q + 1 < n and y[order[q + 1]] < road_end:
                    foll = order[q + 1] + 1
                th = 0.0
                if prec > 0:
                    th = _round3(sh / v[i]) if v[i] > 0 else 9999.99
                x = p[12] * (ln - 0.5) + x_off[i]
                if ln == 6 and merge_frame[i] >= 0:  # drifting from the lane line to the centre
                    x += 0.5 * p[12] * min(max(1.0 - (frame - merge_frame[i]) / 30.0, 0.0), 1.0)
                rows[nr, 0] = i + 1
                rows[nr, 1] = frame
                rows[nr, 2] = _round3(x)
                rows[nr, 3] = y[i]
                rows[nr, 4] = v[i]
                rows[nr, 5] = acc[i]
                rows[nr, 6] = ln
                rows[nr, 7] = prec
                rows[nr, 8] = foll
                rows[nr, 9] = sh
                rows[nr, 10] = th
                nr += 1

        # move (the motion model of mergeirl.dynamics) -------------------------------------
        for ln in (6, 7):
            order = ord6 if ln == 6 else ord7
            n = n6 if ln == 6 else n7
            for q in range(n):
                i = order[q]
                y1, v1 = kinematic_step_scalar(y[i], v[i], acc[i], dt)
                if v1 < 0.0:  # cars do not reverse: stop within the frame
                    C[_C_STOPPED] += 1
                    y1 = y[i] + 0.5 * v[i] * dt
                    v1 = 0.0
                y[i] = _round3(y1)
                v[i] = _round3(v1)

        # merges into frame + 1: a ramp car past its merge point takes a gap beside it -----
        q = 0
        while q < n7:
            i = ord7[q]
            merged = False
            if y[i] >= merge_y[i]:
                kk = 0  # lane-6 cars 0..kk-1 are level with or ahead of i
                while kk < n6 and y[ord6[kk]] >= y[i]:
                    kk += 1
                front = np.inf if kk == 0 else y[ord6[kk - 1]] - length[ord6[kk - 1]] - y[i]
                back = np.inf if kk == n6 else y[i] - length[i] - y[ord6[kk]]
                if front >= min_gap and back >= min_gap:
                    for r in range(n6, kk, -1):
                        ord6[r] = ord6[r - 1]
                    ord6[kk] = i
                    n6 += 1
                    for r in range(q, n7 - 1):
                        ord7[r] = ord7[r + 1]
                    n7 -= 1
                    lane[i] = 6
                    merge_frame[i] = frame + 1
                    C[_C_MERGES] += 1
                    merged = True
            if not merged:
                q += 1

        # exits ------------------------------------------------------------------------------
        w = 0
        for q in range(n6):
            i = ord6[q]
            if y[i] >= sim_end:
                lane[i] = -1
                C[_C_EXITED] += 1
            else:
                ord6[w] = i
                w += 1
        n6 = w
        C[_C_N6] = n6
        C[_C_N7] = n7
        C[_C_FRAME] = frame + 1
    return nr, na


def _accel_grid(ss: StateSpace) -> tuple[np.ndarray, np.ndarray]:
    """Per action, the integer range [lo, hi) of accelerations in 0.001 ft/s^2 whose
    action is that action (so a drawn acceleration written with 3 decimals reads back as
    the same action)."""
    lo, hi = ss.action_interval(np.arange(ss.n_actions))
    lo_k = np.ceil(np.round(lo * 1000.0, 6)).astype(np.int64)
    hi_k = np.ceil(np.round(hi * 1000.0, 6)).astype(np.int64)
    for a in range(ss.n_actions):
        got = ss.action_of(np.array([lo_k[a], hi_k[a] - 1]) / 1000.0)
        if not np.all(got == a) or hi_k[a] <= lo_k[a]:
            raise ValueError(f"action {a}: no 0.001 ft/s^2 grid inside its interval")
    return lo_k, hi_k


def _params() -> np.ndarray:
    values = {"dt": DT, "road_end": ROAD_END, "sim_end": SIM_END, "free_gap": FREE_GAP,
              "ramp_end": RAMP_END, "min_merge_gap": MIN_MERGE_GAP, "ramp_room": RAMP_ROOM,
              "entry_window": ENTRY_WINDOW, "entry_pull": ENTRY_PULL,
              "entry_vmin": ENTRY_SPEED[0], "entry_vmax": ENTRY_SPEED[1],
              "knot_spacing": KNOT_SPACING, "lane_width": LANE_WIDTH, "idm_a": IDM[0],
              "idm_b": IDM[1], "idm_s0": IDM[2], "idm_T": IDM[3]}
    return np.array([values[k] for k in _P_NAMES], dtype=np.float64)


def _traffic(rng: np.random.Generator, ss: StateSpace, policies: np.ndarray, edges: np.ndarray,
             n_main: int, n_ramp: int, progress: bool, transition_ft: float = 0.0
             ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], dict[str, int]]:
    """Simulate until every car has left; returns (rows, car-A rows, per-vehicle arrays, counts).

    ``transition_ft``: the stretch around each inner section bound over which car A's
    policy blends into the next section's (see ``_run_frames``); at most the shortest
    section, so that no position blends more than two sections.
    """
    shortest = float(np.min(np.diff(edges)))
    if not (math.isfinite(transition_ft) and 0.0 <= transition_ft) or (
            edges.size > 2 and transition_ft > shortest):
        raise InputError(f"transition_ft: must be between 0 and the shortest section "
                         f"({shortest:g} ft), got {transition_ft:g}")
    n = n_main + n_ramp
    # per vehicle, by id - 1 (ids are given in order of entry)
    veh = {"length": np.round(rng.uniform(14.0, 17.0, n), 3),
           "width": np.round(rng.uniform(5.8, 6.8, n), 3)}
    x_off = rng.normal(0.0, 0.4, n)
    v_off = rng.normal(0.0, 2.0, n)
    # per mainline car, by order of entry
    is_head = rng.random(n_main) < HEAD_SHARE
    entry_gap = np.where(is_head, rng.uniform(FREE_GAP + 10.0, FREE_GAP + 150.0, n_main),
                         20.0 + rng.gamma(4.0, 10.0, n_main))
    entry_dv = rng.normal(0.0, 1.5, n_main)
    head_dv = rng.normal(0.0, 3.0, n_main)
    # per ramp car: released once mainline car number release[j] has entered
    release = np.sort(rng.integers(0, max(n_main, 1), n_ramp)).astype(np.int64)
    ramp_merge_y = rng.uniform(MERGE_ZONE[0], MERGE_POINT_MAX, n_ramp)
    ramp_speed_off = rng.uniform(-3.0, 1.0, n_ramp)
    ramp_dv = rng.uniform(0.0, 6.0, n_ramp)
    knots = rng.uniform(25.0, 55.0, 8 + int(n * 8.0 / KNOT_SPACING))  # 8 s per vehicle: ample

    y, v = np.zeros(n), np.zeros(n)
    lane = np.zeros(n, dtype=np.int64)
    free = np.zeros(n, dtype=np.bool_)
    merge_y = np.full(n, np.inf)
    merge_frame = np.full(n, -1, dtype=np.int64)
    speed_off = np.zeros(n)
    acc = np.zeros(n)
    ord6 = np.zeros(n + 1, dtype=np.int64)
    ord7 = np.zeros(n + 1, dtype=np.int64)
    C = np.zeros(11, dtype=np.int64)
    C[_C_FRAME] = FRAME0
    cdf = np.ascontiguousarray(np.cumsum(policies, axis=2))
    inner = np.ascontiguousarray(edges[1:-1], dtype=np.float64)
    lo_k, hi_k = _accel_grid(ss)
    p = _params()
    cap = max(CHUNK_FRAMES * 64, 4 * (n + 2))  # rows per call: many frames of a full road
    pool = rng.random(2 * cap)
    rows_out: list[np.ndarray] = []
    car_a_out: list[np.ndarray] = []
    max_frames = 20_000 + 2_000 * n  # a stalled road is a bug, not a long wait
    with tqdm(total=n, unit="veh", desc="simulate", disable=not progress, file=sys.stderr) as bar:
        while not C[_C_DONE]:
            if C[_C_FRAME] - FRAME0 > max_frames:
                raise RuntimeError(f"simulate: traffic did not clear in {max_frames} frames")
            if C[_C_POOL] + 2 * (n + 2) > pool.size:  # fresh uniforms, in a seeded order
                pool = rng.random(2 * cap)
                C[_C_POOL] = 0
            rows = np.empty((cap, _ROW_COLS))
            car_a = np.empty((cap, 6))
            before = int(C[_C_EXITED])
            nr, na = _run_frames(p, C, knots, y, v, veh["length"], x_off, v_off, lane, free,
                                 merge_y, merge_frame, speed_off, ord6, ord7, entry_gap, is_head,
                                 entry_dv, head_dv, release, ramp_merge_y, ramp_speed_off, ramp_dv,
                                 cdf, inner, transition_ft / 2.0, lo_k, hi_k, ss.gap_edges,
                                 ss.relvel_edges, pool, acc,
                                 rows, car_a, CHUNK_FRAMES)
            rows_out.append(rows[:nr].copy())
            car_a_out.append(car_a[:na].copy())
            bar.update(int(C[_C_EXITED]) - before)
    counts = {"n_frames": int(C[_C_FRAME] - FRAME0), "stopped_frames": int(C[_C_STOPPED]),
              "merges": int(C[_C_MERGES])}
    return np.concatenate(rows_out), np.concatenate(car_a_out), veh, counts


def _frames_table(rows: np.ndarray, veh: dict[str, np.ndarray]) -> pd.DataFrame:
    ints = {"vehicle": 0, "frame": 1, "lane": 6, "preceding": 7, "following": 8}
    floats = {"local_x": 2, "local_y": 3, "vel": 4, "acc": 5, "space_headway": 9,
              "time_headway": 10}
    df = pd.DataFrame({**{k: rows[:, c].astype(np.int64) for k, c in ints.items()},
                       **{k: rows[:, c] for k, c in floats.items()}})
    df = df.sort_values(["vehicle", "frame"], kind="stable").reset_index(drop=True)
    idx = df["vehicle"].to_numpy() - 1
    df["total_frames"] = df.groupby("vehicle")["frame"].transform("size").astype(np.int64)
    df["global_time"] = GLOBAL_TIME0 + (df["frame"].to_numpy() - FRAME0) * round(DT * 1000)
    c, s = math.cos(GLOBAL_ANGLE), math.sin(GLOBAL_ANGLE)
    x, y = df["local_x"].to_numpy(), df["local_y"].to_numpy()
    df["global_x"] = np.round(GLOBAL_ORIGIN[0] + c * x - s * y, 3)
    df["global_y"] = np.round(GLOBAL_ORIGIN[1] + s * x + c * y, 3)
    df["length"] = veh["length"][idx]
    df["width"] = veh["width"][idx]
    df["v_class"] = np.int64(2)  # auto
    return df[list(NGSIM_COLUMNS)]


def _car_a_table(a: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame({"vehicle": a[:, 0].astype(np.int64), "frame": a[:, 1].astype(np.int64),
                       "y": a[:, 2], "state": a[:, 3].astype(np.int64),
                       "action": a[:, 4].astype(np.int64), "section": a[:, 5].astype(np.int64)})
    return df.sort_values(["vehicle", "frame"], kind="stable").reset_index(drop=True)


def _negative_gaps(frames: pd.DataFrame) -> int:
    """Lane-6 frames with a leader whose gap (Space_Headway - leader length) is below 0."""
    lead = frames[["vehicle", "frame", "length"]].rename(
        columns={"vehicle": "preceding", "length": "lead_length"})
    f = frames.loc[(frames["lane"] == MAIN_LANE) & (frames["preceding"] > 0),
                   ["preceding", "frame", "space_headway"]]
    j = f.merge(lead, on=["preceding", "frame"], how="inner")
    return int(((j["space_headway"] - j["lead_length"]) < 0).sum())


def simulate(*, options: SimulateOptions | None = None, sections: Sequence[float] | None = None,
             statespace: StateSpace | None = None, progress: bool = False,
             **overrides: Any) -> Simulation:
    """Simulate lane-6 traffic with a merging on-ramp; see the module docstring.

    The settings are ``options`` (default :class:`SimulateOptions`'s) with ``overrides``
    (``seed``, ``n_vehicles``, ``single_policy``, ...) replacing them; a bad value raises
    InputError naming the option.  ``n_vehicles`` counts every vehicle that drives in lane
    6, merged ramp cars included (a share ``RAMP_SHARE`` of them comes from the ramp).
    ``sections`` are the section edges (ft; default: the record's); ``single_policy`` uses
    one reward and policy for the whole road ``[sections[0], sections[-1]]``.  ``statespace``
    (default: the record's, the thesis's) discretises car A's frames.  Every random draw
    comes from ``seed``.
    """
    given = {k: int(v) if isinstance(v, np.integer) else v for k, v in overrides.items()}
    opts = SimulateOptions.make(given, label=str, base=options or SimulateOptions())
    if statespace is not None:
        ss = statespace
    else:
        from mergeirl.statespace import get as get_statespace

        ss = get_statespace(opts.statespace)
    seed, n_vehicles, single_policy = opts.seed, opts.n_vehicles, opts.single_policy
    edges = check_sections(sections) if sections is not None else opts.edges()
    if single_policy:
        edges = np.array([edges[0], edges[-1]])
    bounds = np.column_stack([edges[:-1], edges[1:]])
    styles = section_styles(bounds.shape[0], opts.truth)
    planning = opts.truth == "planning"
    model = true_model(ss, styles, seed=seed)

    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    n_ramp = int(round(RAMP_SHARE * n_vehicles))
    rows, car_a_rows, veh, counts = _traffic(rng, ss, model["policies"], edges,
                                             n_vehicles - n_ramp, n_ramp, progress,
                                             opts.transition_ft)
    frames = _frames_table(rows, veh)
    car_a = _car_a_table(car_a_rows)
    lane6 = frames["lane"].to_numpy() == MAIN_LANE
    stats = {**counts,
             "rows": int(len(frames)),
             "lane6_rows": int(lane6.sum()),
             "lane6_vehicles": int(frames.loc[lane6, "vehicle"].nunique()),
             "ramp_vehicles": n_ramp,
             "car_a_rows": int(len(car_a)),
             "negative_gap_frames": _negative_gaps(frames)}
    truth = {
        "bounds": bounds.tolist(),
        "rewards": model["rewards"].tolist(),
        "c": model["c"].tolist(),
        "policies": model["policies"].tolist(),
        "truth": opts.truth,
        "styles": [{"name": st.name, **{f: getattr(st, f)
                                        for f in (PLAN_FIELDS if planning else STYLE_FIELDS)}}
                   for st in styles],
        "reward_model": ({"form": "planning_reward", "gap_scale": PLAN_GAP_SCALE,
                          "relvel_scale": PLAN_RELVEL_SCALE, "unsafe": PLAN_UNSAFE,
                          "safe_gap": SAFE_GAP, "accel_scale": PLAN_ACCEL_SCALE,
                          "v_open": V_OPEN, "v_close": V_CLOSE} if planning else
                         {"form": "true_reward", "gap_deadband": GAP_DEADBAND, "v_open": V_OPEN,
                          "v_close": V_CLOSE, "safe_gap": SAFE_GAP, "safe_brake": SAFE_BRAKE,
                          "safe_opening": SAFE_OPENING, "sigma": SIGMA, "r_max": R_MAX}),
        "seed": int(seed),
        "n_vehicles": n_vehicles,
        "n_vehicles_counts": "every vehicle that drives in lane 6, merged ramp cars included",
        "single_policy": bool(single_policy),
        "statespace": ss.to_dict(),
        "gamma": GAMMA,
        "transition": {"n_samples": DEFAULT_SAMPLES, "seed": int(seed), "dt": DT,
                       "start": "uniform in cell (no observed points)"},
        "solver": model["solver"],
        "merge_zone": list(MERGE_ZONE),
        "road_end": ROAD_END,
        "transition_ft": float(opts.transition_ft) if bounds.shape[0] > 1 else 0.0,
        "free_gap": FREE_GAP,
        "stats": stats,
    }
    return Simulation(frames=frames, truth=truth, car_a=car_a, stats=stats)


# ----------------------------------------------------------------------------------------
# files


@numba.njit(cache=True, nogil=True)
def _ascii_rows(vals: np.ndarray, decimals: np.ndarray, out: np.ndarray) -> int:
    """Write ``vals[r, j] / 10**decimals[j]`` as fixed-point text, space-separated, one line
    per row, into the byte buffer ``out``; returns the number of bytes written."""
    pos = 0
    digits = np.empty(24, dtype=np.uint8)
    for r in range(vals.shape[0]):
        for j in range(vals.shape[1]):
            if j > 0:
                out[pos] = 32
                pos += 1
            x = vals[r, j]
            if x < 0:
                out[pos] = 45
                pos += 1
                x = -x
            nd = 0
            while x > 0 or nd <= decimals[j]:
                digits[nd] = 48 + x % 10
                x //= 10
                nd += 1
            for k in range(nd - 1, -1, -1):
                if k == decimals[j] - 1:
                    out[pos] = 46
                    pos += 1
                out[pos] = digits[k]
                pos += 1
        out[pos] = 10
        pos += 1
    return pos


def format_ngsim(frames: pd.DataFrame) -> bytes:
    """The native NGSIM text of ``frames``: 18 columns, space-separated, no header; ids as
    integers, every other column with 3 decimals.

    The text is that of ``"%.3f"`` for values on the 0.001 grid (all the simulator writes),
    except that zero is never "-0.000"; values off the grid are rounded to the nearest
    thousandth, ties to even.
    """
    missing = [c for c in NGSIM_COLUMNS if c not in frames.columns]
    if missing:
        raise ValueError(f"format_ngsim: missing columns {missing}")
    decimals = np.array([0 if c in INT_COLUMNS else 3 for c in NGSIM_COLUMNS], dtype=np.int64)
    cols = []
    for c, d in zip(NGSIM_COLUMNS, decimals, strict=True):
        x = frames[c].to_numpy()
        if d == 0:
            cols.append(np.asarray(x, dtype=np.int64))
        else:
            x = np.asarray(x, dtype=np.float64)
            if not np.all(np.abs(x) < 1e12):  # also rules out NaN and inf
                raise ValueError(f"format_ngsim: column {c} has values that are not finite "
                                 "or too large")
            cols.append(np.rint(x * 1000.0).astype(np.int64))
    vals = np.ascontiguousarray(np.column_stack(cols)) if cols else np.zeros((0, 18), np.int64)
    out = np.empty(max(vals.shape[0], 1) * 18 * 22, dtype=np.uint8)
    return out[:_ascii_rows(vals, decimals, out)].tobytes()


def write_ngsim(path: Path | str, frames: pd.DataFrame) -> Path:
    """Write the 18 native NGSIM columns (:func:`format_ngsim`) atomically."""
    return write_bytes(Path(path), format_ngsim(frames))


def simulate_to_dir(out_dir: Path | str, **kwargs: Any) -> dict[str, Path]:
    """Simulate and write ``trajectories-sim.txt`` (native NGSIM), ``truth.json`` and
    ``truth_frames.parquet`` (car A's true states and actions) into ``out_dir``.

    ``kwargs`` go to :func:`simulate`.  Returns the paths by role: ``trajectories``,
    ``truth``, ``truth_frames``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    sim = simulate(**kwargs)
    paths = {
        "trajectories": write_ngsim(out / TRAJECTORIES_FILE, sim.frames),
        "truth_frames": write_parquet(out / TRUTH_FRAMES, sim.car_a,
                                      metadata={"seed": str(sim.truth["seed"])}),
    }
    paths["truth"] = write_json(out / TRUTH_JSON, {**sim.truth, "files": {
        k: p.name for k, p in paths.items()}})
    return paths
