"""Slot assignment policy: contiguous, order-preserving, nobody moves on a join."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from coordinator.slots import assign_slots, moved


def test_first_assignment_is_by_id_and_contiguous():
    assert assign_slots({}, ["b", "a", "c"]) == {"a": 0, "b": 1, "c": 2}


def test_leave_keeps_cyclic_order_and_compacts():
    prev = {"a": 0, "b": 1, "c": 2, "d": 3, "e": 4}
    new = assign_slots(prev, ["a", "c", "d", "e"])
    assert new == {"a": 0, "c": 1, "d": 2, "e": 3}
    assert moved(prev, new) == 3


def test_join_appends_and_moves_nobody():
    prev = {"a": 0, "c": 1, "d": 2}
    new = assign_slots(prev, ["a", "c", "d", "b", "x"])
    assert {k: new[k] for k in prev} == prev
    assert sorted(new.values()) == list(range(5))
    assert moved(prev, new) == 0


@given(st.dictionaries(st.text("abcdef", min_size=1, max_size=3), st.integers(0, 50), max_size=30),
       st.sets(st.text("abcdef", min_size=1, max_size=3), max_size=30))
def test_properties(prev_raw, live):
    # a valid previous map: contiguous slots by the given order
    prev = assign_slots({}, prev_raw)
    new = assign_slots(prev, live)
    assert set(new) == set(live)
    assert sorted(new.values()) == list(range(len(live)))
    survivors = sorted((k, a) for a, k in prev.items() if a in live)
    assert [a for _, a in survivors] == sorted((a for a in new if a in prev), key=new.get)
    assert assign_slots(new, live) == new
