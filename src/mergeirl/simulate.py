"""Synthetic NGSIM-format traffic with known per-section rewards and policies (ground truth).

The road is lane 6 of an I-80-like freeway with an on-ramp lane 7.  Frames are 0.1 s apart.

* Lane-6 ("mainline") cars enter at y = 0 ft behind the previous car with a random gap
  and a speed near that car's; an occasional platoon head enters at its own desired speed
  with a longer gap, so relvel covers several bins.  Cars are recorded until y = 1600 ft.
* Every lane-6 car that has a leader in the same frame is car A: it draws its action from
  the true policy of the section holding its position, ``a ~ pi_m(. | s)`` with s the
  discrete state of (gap, relvel), and its acceleration uniformly within that action's
  interval (on the 0.001 ft/s^2 grid the file is written with).  Positions outside the
  sections use the nearest section's policy.  The front car, whose leader has left the
  road, follows a smoothly varying desired speed (25-55 ft/s) instead.
* Lane-7 ramp cars enter at y = 0 in lane 7, follow the lane-6 speed and merge into lane 6
  at a position drawn in [480, 900] ft into a gap of at least 8 ft front and back (forced
  at 900 ft), becoming the new leader of the lane-6 car behind them, whose gap drops and
  relvel jumps (thesis Ch. 2: car A gets new leaders in the merge zone).  After merging
  they are lane-6 cars and follow the same policies.

True model (DESIGN.md, Ch. 4): section m has a reward ``R_m[s, :]`` on the simplex, a
softmax over actions of ``-(action centre - a*_m(s))^2 / sigma^2`` with the desired
acceleration ``a*_m(s) = k_gap (gap - g*_m) - k_relvel relvel + bias_m`` at the cell centre;
``Q_m`` is the optimal Q of (T, R_m, gamma = 0.99) with T the sampled transition model from
uniform-in-cell starts (Fig 2.5), and ``pi_m = softmax(c_m Q_m)`` (Eq 4.x).  The sections'
styles are pre-merge following (g* = 60 ft), a courteous merge section that opens gaps
(g* = 95 ft, braking bias) and a post-merge section that closes up (g* = 40 ft,
accelerating bias); other section counts interpolate these along the road.

Exactness: every position, speed and acceleration is kept rounded to the 3 decimals the
file holds, and the state a car acts on is computed from exactly the numbers an extractor
reads back: ``gap = Space_Headway - leader's v_Length`` with
``Space_Headway = round(leader y - own y, 3)``, ``relvel = own v_Vel - leader's v_Vel``,
``action = action_of(v_Acc)``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from mergeirl import solve
from mergeirl.dynamics import DEFAULT_SAMPLES, kinematic_step, transition_model
from mergeirl.errors import InputError
from mergeirl.io import write_json, write_parquet, write_text
from mergeirl.mdp import DT, GAMMA
from mergeirl.statespace import StateSpace, thesis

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
MIN_MERGE_GAP = 8.0  # ft, front and back
RAMP_END = 905.0  # ft; the ramp lane ends here (ramp cars stop short of it, by IDM's s0)
RAMP_SHARE = 0.2  # share of the lane-6 vehicles that come from the ramp
HEAD_SHARE = 0.08
KNOT_SPACING = 120.0  # s between the desired speed's knots
ENTRY_WINDOW = 300.0  # ft; entering cars take the mean speed of the lane-6 cars below this
ENTRY_PULL = 0.15  # weight of the desired speed in an entering car's speed  # share of mainline cars entering as platoon heads
FRAME0 = 1
GLOBAL_TIME0 = 1113433135300  # ms; I-80 4:00 pm data start, for a plausible clock
GLOBAL_ORIGIN = (6042000.0, 2133000.0)  # ft, state-plane-like offsets
GLOBAL_ANGLE = 0.35  # rad, road direction in the global frame

# true reward (module docstring): a*_m(s) = K_RELVEL (v*_m(gap) - relvel), with the desired
# closing speed v*_m(gap) = clip((gap - g*_m) / tau_m, -V_OPEN, V_CLOSE)
K_BRAKE = 1.0  # 1/s, response to closing faster than desired
K_ACCEL = 1.0  # 1/s, response to falling behind
GAP_DEADBAND = 0.0  # ft around g* where the desired closing speed is zero
V_OPEN = 8.0  # ft/s, fastest desired opening speed
V_CLOSE = 15.0  # ft/s, fastest desired closing speed
SAFE_GAP = 30.0  # ft: below this gap the reward prefers braking
SAFE_BRAKE = 10.0  # ft/s^2 of extra braking at gap 0
SAFE_OPENING = 0.3  # share of the safety brake while the gap is opening (relvel < 0)
SIGMA = 3.5  # ft/s^2, width of the reward's preference around a*
R_MAX = 0.35  # the largest reward of every state (rows on the simplex)
VI_EPS = 1e-6  # value iteration stopping eps (thesis uses 0.1; finer so Q is near exact)


@dataclass(frozen=True)
class TaskStyle:
    """A section's driving style: desired gap g* (ft), closing time tau (s), rationality c."""

    name: str
    gap_target: float
    tau: float
    c: float


PRE_MERGE = TaskStyle("pre-merge following", 60.0, 12.0, 15.0)
MERGE = TaskStyle("merge: courteous, opens gaps", 80.0, 12.0, 12.0)
POST_MERGE = TaskStyle("post-merge: closes up", 45.0, 12.0, 18.0)
SINGLE = TaskStyle("single policy", 60.0, 12.0, 15.0)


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
        raise InputError(f"--sections: not a list of numbers: {sections!r}") from None
    if edges.size < 2:
        raise InputError(f"--sections: need at least 2 numbers, got {edges.tolist()}")
    if not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
        raise InputError(f"--sections: must be finite and strictly increasing, got {edges.tolist()}")
    return edges


def parse_sections(text: str) -> np.ndarray:
    """``"0,440,840,1200"`` -> section edges (see :func:`check_sections`)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"--sections: not a comma-separated list of numbers: {text!r}") from None
    return check_sections(values)


def section_styles(n_sections: int) -> list[TaskStyle]:
    """One style per section: pre-merge, merge, post-merge for 3; interpolated along the road
    (by section index) for other counts, so neighbouring sections always differ."""
    if n_sections == 1:
        return [SINGLE]
    anchors = (PRE_MERGE, MERGE, POST_MERGE)
    out = []
    for m in range(n_sections):
        t = 2.0 * m / (n_sections - 1)  # 0 .. 2 over the anchors
        i = min(int(t), 1)
        w = t - i
        a, b = anchors[i], anchors[i + 1]
        name = a.name if w == 0 else (b.name if w == 1 else f"{1 - w:.2f} {a.name} + {w:.2f} {b.name}")
        out.append(TaskStyle(name, (1 - w) * a.gap_target + w * b.gap_target,
                             (1 - w) * a.tau + w * b.tau, (1 - w) * a.c + w * b.c))
    return out


def desired_accel(ss: StateSpace, style: TaskStyle) -> np.ndarray:
    """a*(s) at each state's cell centre (ft/s^2): steer relvel toward a desired closing speed
    that grows with the gap, ``K_RELVEL (clip((gap - g*) / tau, -V_OPEN, V_CLOSE) - relvel)``,
    plus a safety brake ``-SAFE_BRAKE max(0, 1 - gap / SAFE_GAP)`` below SAFE_GAP (its full
    strength when not opening, SAFE_OPENING of it when the gap is opening)."""
    gap_c, relvel_c = ss.state_center(np.arange(ss.n_states))
    off = gap_c - style.gap_target
    off = np.sign(off) * np.maximum(np.abs(off) - GAP_DEADBAND, 0.0)
    v_star = np.clip(off / style.tau, -V_OPEN, V_CLOSE)
    err = v_star - relvel_c  # > 0: the car is slower than it wants relative to its leader
    a_star = np.where(err > 0, K_ACCEL, K_BRAKE) * err
    safety = SAFE_BRAKE * np.clip(1.0 - gap_c / SAFE_GAP, 0.0, None)
    a_star -= np.where(relvel_c >= 0, 1.0, SAFE_OPENING) * safety
    centres = ss.action_center(np.arange(ss.n_actions))
    return np.clip(a_star, centres[0], centres[-1])


def true_reward(ss: StateSpace, style: TaskStyle) -> np.ndarray:
    """R[s, :] on the simplex: an affine map ``alpha_s p_s + beta_s`` of the preference
    ``p_s(a) = exp(-(action centre_a - a*(s))^2 / SIGMA^2)`` scaled so that every row sums to
    1 and has the same maximum ``R_MAX``.

    The shared maximum makes the optimal values flat (V* = R_MAX / (1 - gamma) in every
    state, whatever T), so Q* = R + const and the policy softmax(c Q*) is softmax(c R):
    drivers are myopic in this world, and the future term of Q cannot add incentives
    that make the traffic unstable.
    """
    centres = ss.action_center(np.arange(ss.n_actions))
    p = np.exp(-((centres[None, :] - desired_accel(ss, style)[:, None]) ** 2) / SIGMA**2)
    top, total = p.max(axis=1), p.sum(axis=1)
    A = ss.n_actions
    if np.any(R_MAX > top / total) or R_MAX <= 1.0 / A:
        raise ValueError(f"true_reward: R_MAX={R_MAX} must lie in (1/A, {float(np.min(top / total)):.3f}]")
    alpha = (A * R_MAX - 1.0) / (A * top - total)
    beta = R_MAX - alpha * top
    R = alpha[:, None] * p + beta[:, None]
    return R / R.sum(axis=1, keepdims=True)  # exact sums; the change is at rounding level


def true_model(ss: StateSpace, styles: Sequence[TaskStyle], *, seed: int = 0,
               gamma: float = GAMMA) -> dict[str, np.ndarray]:
    """Rewards, c, Q and policies per section: ``pi_m = softmax(c_m Q*(T, R_m, gamma))``.

    T is :func:`transition_model` from uniform-in-cell starts (no observed points) with
    ``seed``; Q is solved by value iteration with a fine tolerance (``VI_EPS``).
    """
    T = transition_model(ss, np.empty(0), np.empty(0), n_samples=DEFAULT_SAMPLES, seed=seed, dt=DT)
    rewards = np.stack([true_reward(ss, st) for st in styles])
    c = np.array([st.c for st in styles], dtype=np.float64)
    Q = np.stack([solve.value_iteration(T, R, gamma, eps=VI_EPS)[1] for R in rewards])
    policies = np.stack([solve.softmax_policy(Q[m], c[m]) for m in range(len(styles))])
    return {"T": T, "rewards": rewards, "c": c, "Q": Q, "policies": policies}


# ----------------------------------------------------------------------------------------
# the traffic


def _desired_speed_curve(rng: np.random.Generator, n_knots: int) -> np.ndarray:
    """Desired speeds (ft/s) at knots KNOT_SPACING s apart, uniform in [25, 55]."""
    return rng.uniform(25.0, 55.0, n_knots)


def _desired_speed(knots: np.ndarray, t: float, spacing: float | None = None) -> float:
    """Cosine interpolation between knots: smooth, slowly varying, within [25, 55]."""
    x = t / (KNOT_SPACING if spacing is None else spacing)
    i = min(int(x), knots.size - 2)
    w = min(max(x - i, 0.0), 1.0)
    w = 0.5 - 0.5 * math.cos(math.pi * w)
    return float((1 - w) * knots[i] + w * knots[i + 1])


def _idm(v: np.ndarray, gap: np.ndarray, dv: np.ndarray, v0: float) -> np.ndarray:
    """Intelligent Driver Model acceleration (ft/s^2), rounded to 3 decimals.

    Drives the unrecorded cars downstream of ROAD_END (and a car with no leader at all),
    so the stream's speed is anchored to the desired speed there.  ``gap`` may be inf.
    """
    a_max, b, s0, headway = 3.0, 5.0, 10.0, 1.2
    s_star = s0 + np.maximum(v * headway + v * dv / (2.0 * math.sqrt(a_max * b)), 0.0)
    gap = np.maximum(gap, 1.0)
    a = a_max * (1.0 - (v / v0) ** 4 - (s_star / gap) ** 2)
    return np.round(np.clip(a, -11.2, a_max), 3)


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


class _Traffic:
    """The vectorised per-frame simulation; lane orders change only on entries, merges, exits."""

    def __init__(self, rng: np.random.Generator, ss: StateSpace, policies: np.ndarray,
                 edges: np.ndarray, n_main: int, n_ramp: int) -> None:
        self.rng, self.ss = rng, ss
        self.cdf = np.cumsum(policies, axis=2)
        self.inner = edges[1:-1]  # section m = searchsorted(inner, y): nearest section outside
        self.lo_k, self.hi_k = _accel_grid(ss)
        self.n_main, self.n_ramp = n_main, n_ramp
        n = n_main + n_ramp
        # per-vehicle state, indexed by vehicle id - 1 (ids given in order of entry)
        self.y = np.zeros(n)
        self.v = np.zeros(n)
        self.length = np.zeros(n)
        self.width = np.zeros(n)
        self.x_off = np.zeros(n)
        self.merge_y = np.full(n, np.inf)
        self.merge_frame = np.full(n, -1, dtype=np.int64)
        self.speed_off = np.zeros(n)
        # mainline draws, by mainline index
        self.entry_gap = 20.0 + rng.gamma(4.0, 10.0, n_main)
        self.is_head = rng.random(n_main) < HEAD_SHARE
        self.entry_gap[self.is_head] = rng.uniform(120.0, 250.0, int(self.is_head.sum()))
        self.entry_dv = rng.normal(0.0, 1.5, n_main)
        # ramp draws, by ramp index: released after mainline car number release[j] enters
        self.release = np.sort(rng.integers(0, max(n_main, 1), n_ramp))
        self.ramp_merge_y = rng.uniform(MERGE_ZONE[0], MERGE_ZONE[1] - 20.0, n_ramp)
        self.ramp_speed_off = rng.uniform(-3.0, 1.0, n_ramp)
        self.ramp_dv = rng.uniform(0.0, 6.0, n_ramp)
        self.knots = _desired_speed_curve(rng, 4 + int(n_main * 3.0 / KNOT_SPACING) + 50)
        self.order6 = np.empty(0, dtype=np.int64)  # lane-6 vehicle indices, front to back
        self.order7 = np.empty(0, dtype=np.int64)
        self.next_id = 0
        self.main_entered = 0
        self.ramp_entered = 0
        self.exited = 0
        self.rows: list[np.ndarray] = []
        self.car_a: list[np.ndarray] = []
        self.stats = {"stopped_frames": 0, "merges": 0}

    # vehicles ----------------------------------------------------------------------------
    def _new_vehicle(self, v: float) -> int:
        i = self.next_id
        self.next_id += 1
        rng = self.rng
        self.y[i] = 0.0
        self.v[i] = round(v, 3)
        self.length[i] = round(float(rng.uniform(14.0, 17.0)), 3)
        self.width[i] = round(float(rng.uniform(5.8, 6.8)), 3)
        self.x_off[i] = float(rng.normal(0.0, 0.4))
        return i

    def _enter(self, frame: int) -> None:
        t = (frame - FRAME0) * DT
        if self.main_entered < self.n_main:
            k = self.main_entered
            rear = self.order6[-1] if self.order6.size else -1
            room = self.y[rear] - self.length[rear] if rear >= 0 else np.inf
            if room >= self.entry_gap[k]:
                v_des = _desired_speed(self.knots, t)
                if rear < 0 or self.is_head[k]:
                    v = v_des + float(self.rng.normal(0.0, 3.0))
                else:
                    # the speed of the stream near the entry, pulled a little toward the
                    # desired speed: copying the rear car alone would ratchet speeds up,
                    # as the rear car is usually still closing its entry gap
                    near = self.order6[self.y[self.order6] < ENTRY_WINDOW]
                    v_stream = float(self.v[near].mean()) if near.size else float(self.v[rear])
                    v = (1 - ENTRY_PULL) * v_stream + ENTRY_PULL * v_des + self.entry_dv[k]
                i = self._new_vehicle(float(np.clip(v, 5.0, 65.0)))
                self.order6 = np.append(self.order6, i)
                self.main_entered += 1
        if self.ramp_entered < self.n_ramp and self.release[self.ramp_entered] < self.main_entered:
            j = self.ramp_entered
            rear = self.order7[-1] if self.order7.size else -1
            room = self.y[rear] - self.length[rear] if rear >= 0 else np.inf
            if room >= 30.0:
                v6 = self.v[self.order6[-1]] if self.order6.size else _desired_speed(self.knots, t)
                i = self._new_vehicle(float(np.clip(v6 - self.ramp_dv[j], 10.0, 65.0)))
                self.merge_y[i] = self.ramp_merge_y[j]
                self.speed_off[i] = self.ramp_speed_off[j]
                self.order7 = np.append(self.order7, i)
                self.ramp_entered += 1

    # one frame ---------------------------------------------------------------------------
    def _lane6_accel(self, frame: int) -> np.ndarray:
        """Accelerations of the lane-6 cars (front to back) in frame ``frame``.

        Cars beyond ROAD_END (not recorded) drive by IDM toward the desired speed, which
        anchors the stream's speed downstream; every other car with a leader acts by the
        true policy.  Car-A rows are kept for those whose leader is recorded too.
        """
        ids = self.order6
        n = ids.size
        acc = np.zeros(n)
        if n == 0:
            return acc
        y, v = self.y[ids], self.v[ids]
        lead_y = np.r_[np.inf, y[:-1]]
        lead_v = np.r_[np.nan, v[:-1]]
        lead_len = np.r_[0.0, self.length[ids[:-1]]]
        buffer = y >= ROAD_END
        buffer[0] = True  # the front car has no leader at all: it drives by IDM too
        v_des = _desired_speed(self.knots, (frame - FRAME0) * DT)
        acc[buffer] = _idm(v[buffer], lead_y[buffer] - lead_len[buffer] - y[buffer],
                           np.nan_to_num(v[buffer] - lead_v[buffer]), v_des)
        pol = np.nonzero(~buffer)[0]
        if pol.size == 0:
            return acc
        me = ids[pol]
        # exactly the numbers an extractor reads back from the file (module docstring)
        space_headway = np.round(lead_y[pol] - y[pol], 3)
        gap = space_headway - lead_len[pol]
        relvel = v[pol] - lead_v[pol]
        state = self.ss.state_of(gap, relvel)
        section = np.searchsorted(self.inner, y[pol], side="right")
        u = self.rng.random((2, pol.size))
        cdf = self.cdf[section, state]
        action = np.minimum((u[0][:, None] >= cdf).sum(axis=1), self.ss.n_actions - 1)
        lo, hi = self.lo_k[action], self.hi_k[action]
        acc[pol] = (lo + np.floor(u[1] * (hi - lo)).astype(np.int64)) / 1000.0
        seen = lead_y[pol] < ROAD_END  # the leader is in the file in this frame
        self.car_a.append(np.column_stack([me + 1, np.full(pol.size, frame), y[pol], state,
                                           action, section])[seen].astype(np.float64))
        return acc

    def _lane7_accel(self) -> np.ndarray:
        """Ramp cars: IDM toward the speed of the lane-6 car beside and ahead of them (plus
        their own offset), behind their lane-7 leader, stopping before the ramp's end."""
        ids = self.order7
        if ids.size == 0:
            return np.zeros(0)
        y, v = self.y[ids], self.v[ids]
        y6 = self.y[self.order6]
        k = np.searchsorted(-y6, -y, side="right") - 1  # order6 runs front to back
        v_side = np.where(k >= 0, self.v[self.order6[np.maximum(k, 0)]], v)
        v0 = np.maximum(v_side + self.speed_off[ids], 5.0)
        gap = np.full(ids.size, np.inf)
        dv = np.zeros(ids.size)
        gap[1:] = self.y[ids[:-1]] - self.length[ids[:-1]] - y[1:]
        dv[1:] = v[1:] - self.v[ids[:-1]]
        end_gap = RAMP_END - y  # the end of the ramp lane is a standing obstacle
        at_end = end_gap < gap
        gap = np.where(at_end, end_gap, gap)
        dv = np.where(at_end, v, dv)
        return _idm(v, gap, dv, v0)

    def _record(self, frame: int, ids: np.ndarray, lane: int, acc: np.ndarray) -> None:
        """Append the file rows of lane ``lane`` (cars front to back) for the recorded cars."""
        keep = self.y[ids] < ROAD_END
        if not keep.any():
            return
        n = ids.size
        lead = np.r_[-1, ids[:-1]]
        follow = np.r_[ids[1:], -1]
        lead_seen = (lead >= 0) & (self.y[np.maximum(lead, 0)] < ROAD_END)
        follow_seen = (follow >= 0) & (self.y[np.maximum(follow, 0)] < ROAD_END)
        prec = np.where(lead_seen, lead + 1, 0)
        foll = np.where(follow_seen, follow + 1, 0)
        sh = np.where(lead_seen, np.round(self.y[np.maximum(lead, 0)] - self.y[ids], 3), 0.0)
        v = self.v[ids]
        th = np.where(lead_seen, np.where(v > 0, np.round(sh / np.where(v > 0, v, 1.0), 3),
                                          9999.99), 0.0)
        x = LANE_WIDTH * (lane - 0.5) + self.x_off[ids]
        if lane == MAIN_LANE:  # a merged ramp car drifts from the lane line to the centre
            since = frame - self.merge_frame[ids]
            drift = np.where(self.merge_frame[ids] >= 0, np.clip(1.0 - since / 30.0, 0.0, 1.0), 0.0)
            x = x + 0.5 * LANE_WIDTH * drift
        rows = np.column_stack([ids + 1, np.full(n, frame), np.round(x, 3), self.y[ids], v, acc,
                                np.full(n, lane), prec, foll, sh, th])
        self.rows.append(rows[keep])

    def _move(self, ids: np.ndarray, acc: np.ndarray) -> None:
        y1, v1 = kinematic_step(self.y[ids], self.v[ids], acc, DT)
        stopped = v1 < 0
        if stopped.any():  # cars do not reverse: stop within the frame
            self.stats["stopped_frames"] += int(stopped.sum())
            v1 = np.where(stopped, 0.0, v1)
            y1 = np.where(stopped, self.y[ids] + 0.5 * self.v[ids] * DT, y1)
        self.y[ids] = np.round(y1, 3)
        self.v[ids] = np.round(v1, 3)

    def _merge(self, frame: int) -> None:
        """Ramp cars past their merge point move into lane 6 when the gap beside them is at
        least MIN_MERGE_GAP ahead and behind; they wait (stopping before RAMP_END) if not."""
        if self.order7.size == 0:
            return
        for i in self.order7[self.y[self.order7] >= self.merge_y[self.order7]]:
            y6 = self.y[self.order6]
            k = int(np.searchsorted(-y6, -self.y[i], side="right"))  # cars 0..k-1 are ahead
            front = (y6[k - 1] - self.length[self.order6[k - 1]] - self.y[i]) if k > 0 else np.inf
            back = (self.y[i] - self.length[i] - y6[k]) if k < y6.size else np.inf
            if front >= MIN_MERGE_GAP and back >= MIN_MERGE_GAP:
                self.order6 = np.insert(self.order6, k, i)
                self.order7 = self.order7[self.order7 != i]
                self.merge_frame[i] = frame
                self.stats["merges"] += 1

    def _exit(self) -> int:
        gone = self.y[self.order6] >= SIM_END
        if gone.any():
            self.order6 = self.order6[~gone]
            self.exited += int(gone.sum())
        return int(gone.sum())

    def done(self) -> bool:
        return (self.main_entered == self.n_main and self.ramp_entered == self.n_ramp
                and self.order6.size == 0 and self.order7.size == 0)

    def step(self, frame: int) -> int:
        """Frame ``frame``: enter, act, record, move, then merge and exit into frame + 1."""
        self._enter(frame)
        acc6 = self._lane6_accel(frame)
        acc7 = self._lane7_accel()
        self._record(frame, self.order6, MAIN_LANE, acc6)
        self._record(frame, self.order7, RAMP_LANE, acc7)
        self._move(self.order6, acc6)
        self._move(self.order7, acc7)
        self._merge(frame + 1)
        return self._exit()


def _frames_table(traffic: _Traffic) -> pd.DataFrame:
    cols = np.concatenate(traffic.rows)
    df = pd.DataFrame({
        "vehicle": cols[:, 0].astype(np.int64),
        "frame": cols[:, 1].astype(np.int64),
        "local_x": cols[:, 2],
        "local_y": cols[:, 3],
        "vel": cols[:, 4],
        "acc": cols[:, 5],
        "lane": cols[:, 6].astype(np.int64),
        "preceding": cols[:, 7].astype(np.int64),
        "following": cols[:, 8].astype(np.int64),
        "space_headway": cols[:, 9],
        "time_headway": cols[:, 10],
    })
    df = df.sort_values(["vehicle", "frame"], kind="stable").reset_index(drop=True)
    idx = df["vehicle"].to_numpy() - 1
    df["total_frames"] = df.groupby("vehicle")["frame"].transform("size").astype(np.int64)
    df["global_time"] = GLOBAL_TIME0 + (df["frame"].to_numpy() - FRAME0) * int(DT * 1000)
    c, s = math.cos(GLOBAL_ANGLE), math.sin(GLOBAL_ANGLE)
    x, y = df["local_x"].to_numpy(), df["local_y"].to_numpy()
    df["global_x"] = np.round(GLOBAL_ORIGIN[0] + c * x - s * y, 3)
    df["global_y"] = np.round(GLOBAL_ORIGIN[1] + s * x + c * y, 3)
    df["length"] = traffic.length[idx]
    df["width"] = traffic.width[idx]
    df["v_class"] = np.int64(2)  # auto
    return df[list(NGSIM_COLUMNS)]


def _car_a_table(traffic: _Traffic) -> pd.DataFrame:
    if not traffic.car_a:
        return pd.DataFrame({c: pd.Series(dtype=np.float64 if c == "y" else np.int64)
                             for c in CAR_A_COLUMNS})
    a = np.concatenate(traffic.car_a)
    df = pd.DataFrame({"vehicle": a[:, 0].astype(np.int64), "frame": a[:, 1].astype(np.int64),
                       "y": a[:, 2], "state": a[:, 3].astype(np.int64),
                       "action": a[:, 4].astype(np.int64), "section": a[:, 5].astype(np.int64)})
    return df.sort_values(["vehicle", "frame"], kind="stable").reset_index(drop=True)


def simulate(*, seed: int = 0, n_vehicles: int = 1500,
             sections: Sequence[float] = DEFAULT_SECTIONS, single_policy: bool = False,
             statespace: StateSpace | None = None, progress: bool = False) -> Simulation:
    """Simulate lane-6 traffic with a merging on-ramp; see the module docstring.

    ``n_vehicles`` counts every vehicle that drives in lane 6, merged ramp cars included
    (a share ``RAMP_SHARE`` of them comes from the ramp).  ``sections`` are the section
    edges (ft); ``single_policy`` uses one reward and policy for the whole road
    ``[sections[0], sections[-1]]``.  Everything random comes from ``seed``.
    """
    ss = statespace if statespace is not None else thesis()
    edges = check_sections(sections)
    if int(n_vehicles) < 2:
        raise InputError(f"--vehicles: need at least 2 vehicles, got {n_vehicles}")
    n_vehicles = int(n_vehicles)
    if single_policy:
        edges = np.array([edges[0], edges[-1]])
    bounds = np.column_stack([edges[:-1], edges[1:]])
    styles = section_styles(bounds.shape[0])
    model = true_model(ss, styles, seed=seed)

    seq = np.random.SeedSequence(seed)
    rng = np.random.default_rng(seq.spawn(1)[0])
    n_ramp = int(round(RAMP_SHARE * n_vehicles))
    traffic = _Traffic(rng, ss, model["policies"], edges, n_vehicles - n_ramp, n_ramp)
    max_frames = 2000 + 400 * n_vehicles  # a stalled road is a bug, not a long wait
    frame = FRAME0
    with tqdm(total=n_vehicles, unit="veh", desc="simulate", disable=not progress,
              file=sys.stderr) as bar:
        while not traffic.done():
            if frame - FRAME0 > max_frames:
                raise RuntimeError(f"simulate: traffic did not clear in {max_frames} frames")
            bar.update(traffic.step(frame))
            frame += 1

    frames = _frames_table(traffic)
    car_a = _car_a_table(traffic)
    lane6 = frames["lane"].to_numpy() == MAIN_LANE
    stats = {**traffic.stats,
             "n_frames": int(frame - FRAME0),
             "rows": int(len(frames)),
             "lane6_rows": int(lane6.sum()),
             "lane6_vehicles": int(frames.loc[lane6, "vehicle"].nunique()),
             "ramp_vehicles": n_ramp,
             "car_a_rows": int(len(car_a)),
             "negative_gap_frames": int(_negative_gaps(frames))}
    truth = {
        "bounds": bounds.tolist(),
        "rewards": model["rewards"].tolist(),
        "c": model["c"].tolist(),
        "policies": model["policies"].tolist(),
        "styles": [{"name": s.name, "gap_target": s.gap_target, "tau": s.tau, "c": s.c}
                   for s in styles],
        "reward_model": {"k_brake": K_BRAKE, "k_accel": K_ACCEL, "v_open": V_OPEN, "v_close": V_CLOSE,
                         "sigma": SIGMA},
        "seed": int(seed),
        "n_vehicles": n_vehicles,
        "n_vehicles_counts": "every vehicle that drives in lane 6, merged ramp cars included",
        "single_policy": bool(single_policy),
        "statespace": ss.to_dict(),
        "gamma": GAMMA,
        "transition": {"n_samples": DEFAULT_SAMPLES, "seed": int(seed), "dt": DT,
                       "start": "uniform in cell (no observed points)"},
        "value_iteration_eps": VI_EPS,
        "merge_zone": list(MERGE_ZONE),
        "road_end": ROAD_END,
        "stats": stats,
    }
    return Simulation(frames=frames, truth=truth, car_a=car_a, stats=stats)


def _negative_gaps(frames: pd.DataFrame) -> int:
    """Lane-6 frames with a leader whose gap (Space_Headway - leader length) is below 0."""
    lead = frames[["vehicle", "frame", "length"]].rename(
        columns={"vehicle": "preceding", "length": "lead_length"})
    f = frames.loc[(frames["lane"] == MAIN_LANE) & (frames["preceding"] > 0),
                   ["preceding", "frame", "space_headway"]]
    j = f.merge(lead, on=["preceding", "frame"], how="inner")
    return int(((j["space_headway"] - j["lead_length"]) < 0).sum())


# ----------------------------------------------------------------------------------------
# files


def write_ngsim(path: Path | str, frames: pd.DataFrame) -> Path:
    """Write the 18 native NGSIM columns, space-separated, no header, atomically.

    Ids are written as integers and every other column with 3 decimals.
    """
    missing = [c for c in NGSIM_COLUMNS if c not in frames.columns]
    if missing:
        raise ValueError(f"write_ngsim: missing columns {missing}")
    df = frames[list(NGSIM_COLUMNS)].copy()
    for c in INT_COLUMNS:
        df[c] = df[c].astype(np.int64)
    for c in NGSIM_COLUMNS:
        if c not in INT_COLUMNS:
            df[c] = df[c].astype(np.float64)
    text = df.to_csv(None, sep=" ", header=False, index=False, float_format="%.3f",
                     lineterminator="\n")
    return write_text(Path(path), text)


def simulate_to_dir(out_dir: Path | str, **kwargs: Any) -> dict[str, Path]:
    """Simulate and write ``trajectories-sim.txt``, ``truth.json`` and ``truth_frames.parquet``.

    ``kwargs`` go to :func:`simulate`.  Returns the paths by role.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = simulate(**kwargs)
    paths = {
        "trajectories": write_ngsim(out / TRAJECTORIES_FILE, sim.frames),
        "truth_frames": write_parquet(out / TRUTH_FRAMES, sim.car_a,
                                      metadata={"seed": str(sim.truth["seed"])}),
    }
    paths["truth"] = write_json(out / TRUTH_JSON, {**sim.truth, "files": {
        k: p.name for k, p in paths.items()}})
    return paths
