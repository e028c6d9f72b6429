"""Which worker steps which target (service.placement.place): by cost, not by count; a target
stays with the worker holding it unless moving it pays; pinned targets never move."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from service.placement import MIN_GAIN_MS, MOVE_COST_MS, place


@dataclass(frozen=True)
class T:
    tid: str


def split(targets, workers, **kw) -> dict:
    return {w: [t.tid for t in ts] for w, ts in place([T(t) for t in targets], workers, **kw)}


def span(plan: dict, cost: dict, home: dict) -> float:
    def load(w, tids):
        return sum(cost[t] + (MOVE_COST_MS if t in home and home[t] != w else 0.0) for t in tids)

    return max(load(w, tids) for w, tids in plan.items())


def test_new_targets_of_unknown_cost_are_dealt_by_count_in_order():
    assert split(["t0", "t1", "t2", "t3", "t4"], ["A", "B"], cost={}, home={}) == {
        "A": ["t0", "t2", "t4"],
        "B": ["t1", "t3"],
    }


def test_new_targets_go_longest_first_to_the_least_loaded_worker():
    cost = {"t0": 34.0, "t1": 14.0, "t2": 14.0, "t3": 14.0, "t4": 14.0}
    plan = split(list(cost), ["A", "B"], cost=cost, home={})
    assert plan == {"A": ["t0", "t4"], "B": ["t1", "t2", "t3"]}  # 48 against 42 ...
    # ... where dealing by count would give 34 + 14 + 14 = 62 on one worker
    assert span(plan, cost, {}) == 48.0


def test_the_measured_eight_targets_split_by_cost_beat_four_plus_four():
    """The issue-10 bench's shape: seven targets at 14 ms and one re-detecting at 34 ms, held
    4 + 4. Moving one 14 ms target off the slow worker takes the frame from 76 to 73 ms (5 x 14
    + 3 for the move); the best split there is, without moves, is 70 (62 | 70)."""
    cost = {f"t{i}": 14.0 for i in range(8)}
    cost["t0"] = 34.0
    home = {f"t{i}": ("A" if i < 4 else "B") for i in range(8)}
    plan = split(list(cost), ["A", "B"], cost=cost, home=home)
    assert span({"A": ["t0", "t1", "t2", "t3"], "B": ["t4", "t5", "t6", "t7"]}, cost, home) == 76.0
    assert span(plan, cost, home) == 14.0 * 5 + MOVE_COST_MS < 76.0 - MIN_GAIN_MS  # 73
    assert len(plan["A"]) == 3 and "t0" in plan["A"]


def test_balanced_held_targets_stay_where_they_are():
    cost = {"t0": 14.0, "t1": 15.0, "t2": 14.5, "t3": 13.0}
    home = {"t0": "A", "t1": "B", "t2": "A", "t3": "B"}
    assert split(["t3", "t2", "t1", "t0"], ["A", "B"], cost=cost, home=home) == {
        "A": ["t2", "t0"],
        "B": ["t3", "t1"],
    }


def test_a_move_that_gains_less_than_it_costs_is_not_made():
    # 20 + 14 against 14: moving the 14 gives 20 | 14 + 14 + 3 = 31, not better than 34 by enough
    cost = {"t0": 20.0, "t1": 14.0, "t2": 14.0}
    home = {"t0": "A", "t1": "A", "t2": "B"}
    plan = split(list(cost), ["A", "B"], cost=cost, home=home)
    assert span(plan, cost, home) <= 34.0
    # a small imbalance inside the move cost: nothing moves
    cost = {"t0": 16.0, "t1": 14.0, "t2": 14.0, "t3": 14.0}
    home = {"t0": "A", "t1": "A", "t2": "B", "t3": "B"}
    assert split(list(cost), ["A", "B"], cost=cost, home=home) == {"A": ["t0", "t1"], "B": ["t2", "t3"]}


def test_pinned_targets_never_move_even_when_that_would_pay():
    cost = {"t0": 30.0, "t1": 30.0, "t2": 30.0, "t3": 5.0}
    home = {"t0": "A", "t1": "A", "t2": "A", "t3": "B"}
    free = split(list(cost), ["A", "B"], cost=cost, home=home)
    assert len(free["A"]) < 3  # unpinned, one of the 30s moves to B
    pinned = split(list(cost), ["A", "B"], cost=cost, home=home, pinned={"t0", "t1", "t2"})
    assert pinned == {"A": ["t0", "t1", "t2"], "B": ["t3"]}


def test_targets_whose_holder_is_not_used_travel_to_the_workers_used():
    # home "C" is not among the workers (busy, or gone): its target is placed like a new one
    plan = split(["t0", "t1", "t2"], ["A", "B"], cost={"t0": 5.0, "t1": 5.0, "t2": 5.0}, home={"t2": "C"})
    assert sorted(t for ts in plan.values() for t in ts) == ["t0", "t1", "t2"]
    assert set(plan) == {"A", "B"}


def test_every_target_is_placed_once_and_only_used_workers_are_returned():
    cost = {f"t{i}": float(i + 1) for i in range(7)}
    plan = split(list(cost), ["A", "B", "C"], cost=cost, home={"t6": "B"})
    placed = [t for ts in plan.values() for t in ts]
    assert sorted(placed) == sorted(cost) and len(placed) == len(set(placed))
    assert split(["t0"], ["A", "B", "C"], cost={}, home={}) == {"A": ["t0"]}


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="at least one worker"):
        place([T("t0")], [], cost={}, home={})
    with pytest.raises(ValueError, match="pinned target t0"):
        place([T("t0")], ["A"], cost={}, home={"t0": "Z"}, pinned={"t0"})
