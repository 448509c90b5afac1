"""Sequence numbers that no single envelope can abuse (issue: far-future seq lock-out, key rotation,
a full disk while the verifier records a seq).

On fc00487 a validly signed envelope with ``seq = 2**63 - 1`` locked every verifier out for good,
the last seq was one number for all keys (a rotated key stayed locked out), and an ``OSError`` of
the sequence store escaped ``verify``, which promises only ``CommandRejected``."""

from __future__ import annotations

import errno
import json
import time

import pytest

from edge_agent import envelope
from edge_agent.envelope import CommandRejected, CommandSigner, seal
from edge_agent.fleetkeys import generate_key
from edge_agent.verifier import CommandVerifier, SeqStore, check_state_file

FLEET = "seqf"
BODY = {"epoch": 1.0, "speedup": 1.0, "alpha": 0.5, "mode": "desync", "n": 1, "slots": {"a": 0}}


def forged_seq(key, seq: int, now: float, kind: str = "cmd") -> bytes:
    """What a holder of ``key`` (a leaked key) can sign: any seq it likes."""
    body = BODY if kind == "cmd" else {"r": 0.5, "cap": 10.0, "base": 100.0}
    return seal(key, {"kind": kind, "fleet": FLEET, "seq": seq, "issued": now, "expires": now + 60.0, "body": body})


@pytest.mark.parametrize("kind", ["cmd", "sig"])
def test_a_far_future_seq_is_rejected_and_locks_nobody_out(kind):
    key = generate_key(kid="coord")
    v = CommandVerifier(key, FLEET, kind=kind)
    now = time.time()
    with pytest.raises(CommandRejected) as ei:
        v.verify(forged_seq(key, envelope.MAX_SEQ, now, kind), now)
    assert ei.value.reason == "future"
    # the honest signer's next envelope is obeyed at once
    raw = CommandSigner(key, None, FLEET).sign(BODY if kind == "cmd" else {"r": 0.1, "cap": 1.0, "base": 2.0},
                                               ttl=30.0, kind=kind)
    assert v.verify(raw, time.time())["seq"] > 0
    assert v.counters["future"] == 1 and v.counters["accepted"] == 1


def test_a_seq_just_inside_the_bound_holds_only_its_own_key_back():
    """Within the bound a leaked key can still raise its own key's last seq; the rotated key is
    judged on its own sequence, so the fleet obeys it in the next re-sign."""
    old, new = generate_key(kid="k-old"), generate_key(kid="k-new")
    v = CommandVerifier([old.public_only(), new.public_only()], FLEET)
    now = time.time()
    ahead = int((now + envelope.SEQ_AHEAD_S - 5.0) * 1e6)
    v.verify(forged_seq(old, ahead, now), now)
    with pytest.raises(CommandRejected) as ei:       # the honest old-key signer is held back ...
        v.verify(CommandSigner(old, None, FLEET).sign(BODY, ttl=30.0), time.time())
    assert ei.value.reason == "replayed"
    rotated = CommandSigner(new, None, FLEET).sign(BODY, ttl=30.0)
    assert v.verify(rotated, time.time())            # ... the rotated key is not
    assert v.last_seq_of("k-new") < v.last_seq_of("k-old") == ahead


def test_the_seq_store_keeps_one_maximum_per_key_and_reads_version_1(tmp_path):
    p = tmp_path / "f.lastseq.json"
    p.write_text(json.dumps({"tclfleet_seq": 1, "last_seq": {"cmd": 500}}))
    st = SeqStore(p)
    assert st.initial("cmd", "any") == 500          # a v1 value is a floor for every key
    st.advance("cmd", 900, "a")
    st.advance("cmd", 700, "b")
    again = SeqStore(p)
    assert again.initial("cmd", "a") == 900 and again.initial("cmd", "b") == 700 and again.initial("cmd", "c") == 500
    assert json.loads(p.read_text())["tclfleet_seq"] == 2


def test_a_full_disk_is_a_rejection_not_an_escape(tmp_path, monkeypatch):
    key = generate_key(kid="coord")
    store = SeqStore(tmp_path / "f.lastseq.json")
    v = CommandVerifier(key, FLEET, seq_store=store)
    signer = CommandSigner(key, None, FLEET)
    import edge_agent.verifier as vm

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(vm, "atomic_write", full)
    raw = signer.sign(BODY, ttl=30.0)
    with pytest.raises(CommandRejected) as ei:
        v.verify(raw, time.time())
    assert ei.value.reason == "state_io" and "No space" in ei.value.detail
    assert v.last_seq == -1 and store.errors == 1      # nothing recorded, nothing obeyed
    monkeypatch.undo()
    assert v.verify(raw, time.time())["seq"] == signer.last_seq   # the same command once the disk has room


def test_a_torn_state_file_is_refused_naming_it(tmp_path):
    (tmp_path / f"{FLEET}.lastseq.json").write_text('{"tclfleet_seq": 2, "last_se')
    with pytest.raises(ValueError, match="lastseq.json"):
        check_state_file(tmp_path, FLEET)
