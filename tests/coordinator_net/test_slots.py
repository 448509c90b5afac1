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


def test_book_holds_an_absent_agents_slot_and_gives_it_back():
    from coordinator.slots import SlotBook

    book = SlotBook(hold_s=30.0)
    ids = [f"a{i:02d}" for i in range(10)]
    first = book.update(ids, now=0.0)
    assert first == {a: i for i, a in enumerate(ids)} and book.n_layout == 10
    # half the fleet out of reach (a partition): nobody on this side moves, α still tiles 10 slots
    near = ids[::2]
    during = book.update(near, now=5.0)
    assert during == {a: first[a] for a in near} and book.n_layout == 10
    # a new agent joins during the hold: after the held slots, nobody moves
    joined = book.update(near + ["zz"], now=6.0)
    assert joined["zz"] == 10 and all(joined[a] == first[a] for a in near)
    # the far side back within the hold: every agent at its own slot, nothing compacted
    back = book.update(ids + ["zz"], now=20.0)
    assert {a: back[a] for a in ids} == first and book.compactions == 0
    assert moved(first, back) == 0


def test_book_compacts_when_a_hold_expires():
    from coordinator.slots import SlotBook

    book = SlotBook(hold_s=30.0)
    book.update("abcde", now=0.0)
    assert book.update("acde", now=10.0) == {"a": 0, "c": 2, "d": 3, "e": 4}
    # still away after the hold: the layout compacts exactly as assign_slots would
    assert book.update("acde", now=41.0) == assign_slots({"a": 0, "b": 1, "c": 2, "d": 3, "e": 4}, "acde")
    assert book.compactions == 1 and book.n_layout == 4


@given(st.lists(st.sets(st.sampled_from("abcdefgh")), min_size=1, max_size=8))
def test_book_without_hold_is_the_plain_policy(steps):
    from coordinator.slots import SlotBook

    book, prev = SlotBook(hold_s=0.0), {}
    for t, live in enumerate(steps):
        prev = assign_slots(prev, live)
        assert book.update(live, now=float(t)) == prev


def test_book_rejects_a_negative_hold():
    import pytest

    from coordinator.slots import SlotBook

    with pytest.raises(ValueError, match="hold"):
        SlotBook(hold_s=-1.0)


def test_command_body_layout_bounds_the_slots():
    import pytest

    from edge_agent.envelope import CommandRejected, check_body

    base = {"epoch": 0.0, "speedup": 1.0, "alpha": 0.5, "mode": "desync"}
    # two live agents in a layout of four slots (two held): valid
    assert check_body("cmd", {**base, "n": 2, "layout": 4, "slots": {"a": 0, "b": 3}})["layout"] == 4
    with pytest.raises(CommandRejected, match="slots.b"):
        check_body("cmd", {**base, "n": 2, "slots": {"a": 0, "b": 3}})           # no layout: slots < n
    with pytest.raises(CommandRejected, match="layout"):
        check_body("cmd", {**base, "n": 3, "layout": 2, "slots": {"a": 0, "b": 1}})
