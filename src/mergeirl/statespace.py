"""Discrete states and actions of car A (thesis Tables 2.1 and 2.2): the one source of truth.

A state is a pair (gap bin, relative-velocity bin), ``state = gap_bin * n_relvel + relvel_bin``.

* gap x_AC (ft): Space_Headway minus the leader's length.  Thesis bins (14):
  <0, 0-14, 14-28, ..., 126-140, 140-168, 168-196, >196.  Gap bin 0 is the smallest gap.
* relative velocity v_AC = v_A - v_C (ft/s).  Thesis bins (11) in the thesis's order:
  >45, 35..45, 25..35, 15..25, 5..15, -5..5, ..., <-45.  Relvel bin 0 is the *highest*
  closing speed, as in Table 2.2.
* action: car A's acceleration (ft/s^2), edges -9, -4.8, -0.6, 0.6, 4.8, 9; actions
  0..6 = high/medium/low braking, zero, low/medium/high acceleration.  For sampling an
  acceleration within an action the outer bins are closed at -11.2 and 11.2.

Bin convention (written down here, once): every bin is half-open ``[low, high)``, so a
value equal to an edge falls in the bin *above* it.  For relvel this means 45.0 is in
">45" and 5.0 is in "5..15".

Configs: :func:`thesis` (default), :func:`fine` (the thesis's Ch. 5 proposal of finer bins
for small gaps) and :func:`from_toml` (any edges).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mergeirl.errors import InputError

THESIS_GAP_EDGES = (0.0, 14.0, 28.0, 42.0, 56.0, 70.0, 84.0, 98.0, 112.0, 126.0, 140.0, 168.0, 196.0)
THESIS_RELVEL_EDGES = (-45.0, -35.0, -25.0, -15.0, -5.0, 5.0, 15.0, 25.0, 35.0, 45.0)
THESIS_ACCEL_EDGES = (-9.0, -4.8, -0.6, 0.6, 4.8, 9.0)
FINE_GAP_EDGES = (0.0, 7.0, 14.0, 21.0, 28.0, 35.0, 42.0, 56.0, 70.0, 84.0, 98.0, 112.0, 126.0,
                  140.0, 168.0, 196.0)
ACTION_NAMES = ("high brake", "medium brake", "low brake", "zero", "low accel", "medium accel",
                "high accel")


def _check_edges(name: str, edges: Any) -> np.ndarray:
    if isinstance(edges, str | bytes | dict) or (
            isinstance(edges, list | tuple)
            and not all(isinstance(v, int | float | np.number) and not isinstance(v, bool)
                        for v in edges)):
        raise InputError(f"state space: {name} must be a non-empty list of numbers, "
                         f"got {edges!r:.80}")
    try:
        arr = np.asarray(edges, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"state space: {name} must be a non-empty list of numbers, "
                         f"got {edges!r:.80}") from None
    if arr.ndim != 1 or arr.size < 1:
        raise InputError(f"state space: {name} must be a non-empty list of numbers")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"state space: {name} must be finite numbers")
    if np.any(np.diff(arr) <= 0):
        raise InputError(f"state space: {name} must be strictly increasing, got {arr.tolist()}")
    return arr


@dataclass(frozen=True, eq=False)
class StateSpace:
    """Bin edges (inner edges, ascending) and the finite ranges used to close the open bins.

    ``gap_range``/``relvel_range`` close the open outer state bins when points are drawn
    uniformly within a cell (transition model, unseen states); ``accel_range`` closes the
    outer action bins (thesis: -11.2 and 11.2).
    """

    gap_edges: np.ndarray
    relvel_edges: np.ndarray
    accel_edges: np.ndarray
    gap_range: tuple[float, float] = (-14.0, 252.0)
    relvel_range: tuple[float, float] = (-60.0, 60.0)
    accel_range: tuple[float, float] = (-11.2, 11.2)
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        g = _check_edges("gap_edges", self.gap_edges)
        r = _check_edges("relvel_edges", self.relvel_edges)
        a = _check_edges("accel_edges", self.accel_edges)
        object.__setattr__(self, "gap_edges", g)
        object.__setattr__(self, "relvel_edges", r)
        object.__setattr__(self, "accel_edges", a)
        for nm, rng, edges in (("gap_range", self.gap_range, g), ("relvel_range", self.relvel_range, r),
                               ("accel_range", self.accel_range, a)):
            pair = _check_edges(nm, rng)
            if pair.size != 2:
                raise InputError(f"state space: {nm} must be two numbers [low, high]")
            lo, hi = float(pair[0]), float(pair[1])
            if not (lo < edges[0] and hi > edges[-1]):
                raise InputError(f"state space: {nm} {[lo, hi]} must enclose all edges")
            object.__setattr__(self, nm, (lo, hi))

    def __eq__(self, other: object) -> bool:
        # dataclass equality would compare the edge arrays with ==, which numpy cannot reduce
        if not isinstance(other, StateSpace):
            return NotImplemented
        a, b = self.to_dict(), other.to_dict()
        a.pop("name"), b.pop("name")
        return a == b

    def __hash__(self) -> int:
        d = self.to_dict()
        return hash(tuple(tuple(v) for k, v in sorted(d.items()) if k != "name"))

    # sizes -------------------------------------------------------------------------------
    @property
    def n_gap(self) -> int:
        return int(self.gap_edges.size + 1)

    @property
    def n_relvel(self) -> int:
        return int(self.relvel_edges.size + 1)

    @property
    def n_states(self) -> int:
        return self.n_gap * self.n_relvel

    @property
    def n_actions(self) -> int:
        return int(self.accel_edges.size + 1)

    # continuous -> discrete ------------------------------------------------------------------
    def gap_bin(self, gap: Any) -> np.ndarray:
        return np.searchsorted(self.gap_edges, np.asarray(gap, dtype=np.float64), side="right")

    def relvel_bin(self, relvel: Any) -> np.ndarray:
        asc = np.searchsorted(self.relvel_edges, np.asarray(relvel, dtype=np.float64), side="right")
        return (self.n_relvel - 1) - asc

    def state_of(self, gap: Any, relvel: Any) -> np.ndarray:
        """State ids of continuous (gap ft, relvel ft/s); NaN inputs are an error."""
        g = np.asarray(gap, dtype=np.float64)
        r = np.asarray(relvel, dtype=np.float64)
        if np.isnan(g).any() or np.isnan(r).any():
            raise ValueError("state_of: gap and relvel must not be NaN")
        return (self.gap_bin(g) * self.n_relvel + self.relvel_bin(r)).astype(np.int64)

    def action_of(self, accel: Any) -> np.ndarray:
        """Action ids of accelerations (ft/s^2)."""
        a = np.asarray(accel, dtype=np.float64)
        if np.isnan(a).any():
            raise ValueError("action_of: accel must not be NaN")
        return np.searchsorted(self.accel_edges, a, side="right").astype(np.int64)

    # discrete -> continuous ------------------------------------------------------------------
    def split_state(self, state: Any) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(state, dtype=np.int64)
        return s // self.n_relvel, s % self.n_relvel

    def gap_interval(self, gap_bin: Any) -> tuple[np.ndarray, np.ndarray]:
        """[low, high) of gap bins, the open outer bins closed by ``gap_range``."""
        full = np.concatenate([[self.gap_range[0]], self.gap_edges, [self.gap_range[1]]])
        b = np.asarray(gap_bin, dtype=np.int64)
        return full[b], full[b + 1]

    def relvel_interval(self, relvel_bin: Any) -> tuple[np.ndarray, np.ndarray]:
        """[low, high) of relvel bins (bin 0 is the highest), closed by ``relvel_range``."""
        full = np.concatenate([[self.relvel_range[0]], self.relvel_edges, [self.relvel_range[1]]])
        asc = (self.n_relvel - 1) - np.asarray(relvel_bin, dtype=np.int64)
        return full[asc], full[asc + 1]

    def cell(self, state: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(gap_lo, gap_hi, relvel_lo, relvel_hi) of states, finite."""
        gb, rb = self.split_state(state)
        glo, ghi = self.gap_interval(gb)
        rlo, rhi = self.relvel_interval(rb)
        return glo, ghi, rlo, rhi

    def state_center(self, state: Any) -> tuple[np.ndarray, np.ndarray]:
        glo, ghi, rlo, rhi = self.cell(state)
        return (glo + ghi) / 2, (rlo + rhi) / 2

    def action_interval(self, action: Any) -> tuple[np.ndarray, np.ndarray]:
        """[low, high) of actions, outer bins closed at ``accel_range`` (thesis: +-11.2)."""
        full = np.concatenate([[self.accel_range[0]], self.accel_edges, [self.accel_range[1]]])
        a = np.asarray(action, dtype=np.int64)
        return full[a], full[a + 1]

    def action_center(self, action: Any) -> np.ndarray:
        lo, hi = self.action_interval(action)
        return (lo + hi) / 2

    # labels ----------------------------------------------------------------------------------
    def gap_labels(self) -> list[str]:
        e = [f"{x:g}" for x in self.gap_edges]
        return [f"<{e[0]}"] + [f"{e[i]}-{e[i + 1]}" for i in range(len(e) - 1)] + [f">{e[-1]}"]

    def relvel_labels(self) -> list[str]:
        e = [f"{x:g}" for x in self.relvel_edges]
        asc = [f"<{e[0]}"] + [f"{e[i]}..{e[i + 1]}" for i in range(len(e) - 1)] + [f">{e[-1]}"]
        return asc[::-1]

    def state_labels(self) -> list[str]:
        g, r = self.gap_labels(), self.relvel_labels()
        return [f"gap {g[i]} / dv {r[j]}" for i in range(self.n_gap) for j in range(self.n_relvel)]

    def action_labels(self) -> list[str]:
        if self.n_actions == len(ACTION_NAMES):
            return list(ACTION_NAMES)
        return [f"a{k}" for k in range(self.n_actions)]

    # serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "gap_edges": self.gap_edges.tolist(),
            "relvel_edges": self.relvel_edges.tolist(),
            "accel_edges": self.accel_edges.tolist(),
            "gap_range": list(self.gap_range),
            "relvel_range": list(self.relvel_range),
            "accel_range": list(self.accel_range),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StateSpace:
        """The state space of a :meth:`to_dict` record; anything else raises InputError."""
        if not isinstance(d, dict):
            raise InputError(f"state space: must be a table of bin edges, got {type(d).__name__}")
        known = {"name", "gap_edges", "relvel_edges", "accel_edges", "gap_range", "relvel_range",
                 "accel_range"}
        unknown = set(d) - known
        if unknown:
            raise InputError(f"state space: unknown keys {sorted(unknown)}")
        base = thesis()
        kw: dict[str, Any] = {k: d.get(k, getattr(base, k)) for k in known if k != "name"}
        return cls(**{k: (tuple(v) if k.endswith("_range") and isinstance(v, list | tuple)  # type: ignore[arg-type]
                          else v)
                      for k, v in kw.items()},
                   name=str(d.get("name", "custom")))


def thesis() -> StateSpace:
    """The thesis's bins (Tables 2.1/2.2): 14 x 11 = 154 states, 7 actions."""
    return StateSpace(np.array(THESIS_GAP_EDGES), np.array(THESIS_RELVEL_EDGES),
                      np.array(THESIS_ACCEL_EDGES), name="thesis")


def fine() -> StateSpace:
    """Finer gap bins below 42 ft (7 ft wide), the thesis's Ch. 5 proposal: 17 x 11 = 187 states."""
    return StateSpace(np.array(FINE_GAP_EDGES), np.array(THESIS_RELVEL_EDGES),
                      np.array(THESIS_ACCEL_EDGES), name="fine")


PRESETS = {"thesis": thesis, "fine": fine}


def from_toml(path: Path | str) -> StateSpace:
    """Read a state space from a TOML file: top-level keys, or a ``[statespace]`` table.

    Keys: ``gap_edges``, ``relvel_edges``, ``accel_edges`` (inner edges, ascending) and
    optionally ``gap_range``, ``relvel_range``, ``accel_range``; missing keys take the
    thesis's values.
    """
    from mergeirl.io import read_text

    path = Path(path)
    try:
        data = tomllib.loads(read_text(path, "a state-space TOML file of bin edges"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    data = data.get("statespace", data)
    if not isinstance(data, dict):
        raise InputError(f"{path}: [statespace] must be a table of bin edges")
    try:
        return StateSpace.from_dict({"name": path.stem, **data})
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def get(spec: str | None) -> StateSpace:
    """A preset name (``thesis``, ``fine``) or a path to a TOML file; ``None`` is the thesis's."""
    if spec is None or spec == "thesis":
        return thesis()
    if spec in PRESETS:
        return PRESETS[spec]()
    if Path(spec).is_dir():
        raise InputError(f"{spec}: a folder, not a state space (thesis, fine, or a .toml file)")
    if Path(spec).suffix == ".toml" or Path(spec).exists():
        return from_toml(spec)
    raise InputError(f"state space: unknown preset {spec!r} (choose thesis, fine, or a .toml file)")
