"""Tests of the state space: bins, ids both ways, labels, configs (Tables 2.1/2.2)."""

import numpy as np
import pytest

from mergeirl import statespace
from mergeirl.errors import InputError


def test_thesis_sizes_and_half_open_bins():
    ss = statespace.thesis()
    assert (ss.n_states, ss.n_actions) == (154, 7)
    # gap 0 is in "0-14" (bin 1); relvel 45 is in ">45" (bin 0); relvel 5 in "5..15" (bin 4)
    assert ss.state_of(0.0, 45.0) == 1 * 11 + 0
    assert ss.state_of(-0.1, 5.0) == 0 * 11 + 4
    assert ss.state_of(1e6, -1e6) == 153
    # each action bin is [low, high): -9 starts "medium brake", -0.6 starts "zero"
    assert ss.action_of([-20, -9, -0.6, 0.0, 0.6, 9, 20]).tolist() == [0, 1, 3, 3, 4, 6, 6]


def test_ids_round_trip_through_cells():
    ss = statespace.thesis()
    s = np.arange(ss.n_states)
    g, r = ss.state_center(s)
    assert np.array_equal(ss.state_of(g, r), s)
    a = np.arange(ss.n_actions)
    assert np.array_equal(ss.action_of(ss.action_center(a)), a)
    lo, hi = ss.action_interval(a)
    assert lo[0] == -11.2 and hi[-1] == 11.2
    assert len(ss.state_labels()) == ss.n_states and ss.relvel_labels()[0] == ">45"


def test_equality_and_configs(tmp_path):
    assert statespace.thesis() == statespace.get("thesis")
    assert statespace.thesis() != statespace.fine()
    assert len({statespace.thesis(), statespace.get(None)}) == 1
    assert statespace.fine().n_states == 17 * 11
    p = tmp_path / "ss.toml"
    p.write_text("[statespace]\ngap_edges = [0, 20, 40]\n")
    ss = statespace.get(str(p))
    assert ss.n_gap == 4 and ss.n_relvel == 11
    p.write_text("gap_edges = [0, 20, 10]\n")
    with pytest.raises(InputError, match="strictly increasing"):
        statespace.get(str(p))
    with pytest.raises(InputError, match="unknown preset"):
        statespace.get("nonsense")
