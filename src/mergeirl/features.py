"""Car A's continuous features per frame: the leader join, gap, relvel, accel, trajectories.

Car A is any vehicle in the study lane (lane 6 of I-80, the rightmost lane beside the
on-ramp); its leader, car C, is the vehicle NGSIM names in ``Preceding`` for the same
frame, whatever lane that vehicle's row is in (its row is used as is).  Thesis Tables
2.1/2.2 and docs/design.md, "Thesis parameters":

* gap x_AC (ft) = Space_Headway (front to front) minus the leader's length.  When
  Space_Headway is missing or 0, the front-to-front distance is the leader's Local_Y minus
  car A's; when the leader's length is 0 or missing, ``default_length`` (14 ft) is used.
* relvel v_AC (ft/s) = car A's v_Vel minus the leader's.
* accel (ft/s^2) = car A's v_Acc.

Frames without a usable leader are dropped and counted by reason (:data:`DROP_REASONS`).
A trajectory is a vehicle's run of consecutive kept frames: a frame gap -- the vehicle
left the lane (a lane change, weaving into lane 5 or 7 and back) or a frame was dropped --
starts a new trajectory, so frames within a trajectory are always 0.1 s apart.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: Why a study-lane frame is dropped, in the order the reasons are tested.
DROP_REASONS = ("no_leader", "leader_missing_in_frame", "missing_value")
REQUIRED = ("vehicle", "frame", "lane", "preceding", "local_y", "length", "vel", "acc",
            "space_headway")
OUTPUT_COLUMNS = ("vehicle", "trajectory", "frame", "y", "vel", "gap", "relvel", "accel")


def _empty() -> pd.DataFrame:
    return pd.DataFrame({c: np.zeros(0, dtype=np.int64 if c in ("vehicle", "trajectory", "frame")
                                     else np.float64) for c in OUTPUT_COLUMNS})


class _RowFinder:
    """Row positions of (vehicle, frame) pairs, by binary search over the sorted pair keys
    (several times faster than a hash lookup at NGSIM sizes)."""

    def __init__(self, vehicle: np.ndarray, frame: np.ndarray) -> None:
        self.lo = int(frame.min())
        self.span = int(frame.max()) - self.lo + 1
        if int(np.abs(vehicle).max()) >= (2**62) // self.span:
            raise ValueError("car_a_frames: vehicle ids too large to key with frames")
        key = vehicle * self.span + (frame - self.lo)
        if np.all(key[1:] > key[:-1]):  # NGSIM files come sorted by (vehicle, frame)
            self.order = None
            self.sorted = key
        else:
            self.order = np.argsort(key, kind="stable")
            self.sorted = key[self.order]
            if np.any(self.sorted[1:] == self.sorted[:-1]):
                raise ValueError("car_a_frames: frames has repeated (vehicle, frame) rows; "
                                 "drop them first (ngsim.read_frames does)")

    def find(self, vehicle: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Row of each pair, -1 where there is none."""
        f = frame - self.lo
        q = vehicle * self.span + f
        inside = (f >= 0) & (f < self.span)
        pos = np.minimum(np.searchsorted(self.sorted, q), self.sorted.size - 1)
        hit = inside & (self.sorted[pos] == q)
        rows = pos if self.order is None else self.order[pos]
        return np.where(hit, rows, -1)


def segment(vehicle: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Trajectory id (0, 1, ...) of rows sorted by (vehicle, frame): a new id at every new
    vehicle and at every frame gap."""
    if vehicle.size == 0:
        return np.zeros(0, dtype=np.int64)
    new = np.ones(vehicle.size, dtype=bool)
    new[1:] = (vehicle[1:] != vehicle[:-1]) | (frame[1:] - frame[:-1] != 1)
    return np.cumsum(new, dtype=np.int64) - 1


def car_a_frames(frames: pd.DataFrame, *, lane: int = 6, default_length: float = 14.0
                 ) -> tuple[pd.DataFrame, dict[str, int]]:
    """Car-A frames of ``lane`` with their leader's features, and the drop counts by reason.

    Returns a table with columns vehicle, trajectory (int64, unique over the table, 0..n-1
    in (vehicle, frame) order), frame, y (car A's Local_Y, ft), vel (ft/s), gap (ft),
    relvel (ft/s) and accel (ft/s^2), sorted by (vehicle, frame), and a dict with one count
    per :data:`DROP_REASONS`: ``no_leader`` (Preceding is 0), ``leader_missing_in_frame``
    (the Preceding vehicle has no row in that frame) and ``missing_value`` (a feature is
    not finite, e.g. a missing v_Vel in the combined csv).

    ``frames`` is the table of :func:`mergeirl.ngsim.read_frames`, holding *all* lanes (the
    leader may be in any lane); (vehicle, frame) pairs must be unique.
    """
    missing = [c for c in REQUIRED if c not in frames.columns]
    if missing:
        raise ValueError(f"car_a_frames: frames lack columns {missing}")
    if not default_length > 0:
        raise ValueError(f"car_a_frames: default_length must be > 0, got {default_length}")
    dropped = dict.fromkeys(DROP_REASONS, 0)
    vehicle_all = frames["vehicle"].to_numpy(np.int64)
    frame_all = frames["frame"].to_numpy(np.int64)
    own = np.flatnonzero(frames["lane"].to_numpy() == lane)
    if own.size == 0:
        return _empty(), dropped
    finder = _RowFinder(vehicle_all, frame_all)

    pre = frames["preceding"].to_numpy(np.int64)[own]
    has_pre = pre != 0
    leader = np.full(own.size, -1, dtype=np.int64)
    leader[has_pre] = finder.find(pre[has_pre], frame_all[own][has_pre])
    found = leader >= 0
    dropped["no_leader"] = int((~has_pre).sum())
    dropped["leader_missing_in_frame"] = int((has_pre & ~found).sum())
    own, lead = own[found], leader[found]

    col = {c: frames[c].to_numpy(np.float64) for c in ("local_y", "length", "vel", "acc",
                                                        "space_headway")}
    y = col["local_y"][own]
    lead_len = col["length"][lead]
    lead_len = np.where(lead_len > 0, lead_len, default_length)  # 0 or NaN -> default
    headway = col["space_headway"][own]
    no_headway = (headway == 0) | np.isnan(headway)  # missing or 0
    headway = np.where(no_headway, col["local_y"][lead] - y, headway)
    gap = headway - lead_len
    vel = col["vel"][own]
    relvel = vel - col["vel"][lead]
    accel = col["acc"][own]
    ok = np.isfinite(gap) & np.isfinite(relvel) & np.isfinite(accel) & np.isfinite(y) & \
        np.isfinite(vel)
    dropped["missing_value"] = int((~ok).sum())

    vehicle, frame = vehicle_all[own], frame_all[own]
    keep = np.flatnonzero(ok)
    same = vehicle[keep[1:]] == vehicle[keep[:-1]]
    if not np.all((vehicle[keep[1:]] > vehicle[keep[:-1]]) | (same & (frame[keep[1:]] >
                                                                    frame[keep[:-1]]))):
        keep = keep[np.lexsort((frame[keep], vehicle[keep]))]
    vehicle, frame = vehicle[keep], frame[keep]
    out = pd.DataFrame({"vehicle": vehicle, "trajectory": segment(vehicle, frame), "frame": frame,
                        "y": y[keep], "vel": vel[keep], "gap": gap[keep], "relvel": relvel[keep],
                        "accel": accel[keep]}, copy=False)
    return out, dropped
