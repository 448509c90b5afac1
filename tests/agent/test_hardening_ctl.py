"""The production profile of harness control (issue 12): ``ctl`` frames over a real Zenoh router.

* ``[harness] control = "off"`` (the default of ``tclfleet agent``): every ctl frame is dropped
  and counted (``drop_ctl_disabled``), nothing changes.
* ``"open"`` (the fleet harness): plain ctl frames are obeyed, but a clock fault beyond the
  configured bounds is refused (``drop_ctl_clock_bound``) and a forged ``seq = 2**62`` is refused
  (``drop_ctl_seq_future``), so the harness's next frame still applies.
* ``"signed"``: only envelopes of kind ``"ctl"`` signed with the harness key pass; a command
  envelope signed with the same key is not a ctl frame, nor the reverse, and replays are refused.
"""

from __future__ import annotations

import time

import pytest
import zenoh
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory

from edge_agent import wire
from edge_agent.config import AgentConfig, agent_config
from edge_agent.envelope import CommandSigner
from edge_agent.fleetkeys import generate_key, save_key
from tclbase import keyexpr
from tclbase.errors import ConfigError
from tclbase.zsession import open_session

FLEET = "hctl"
DROP_ALL = {"seed": 1, "default": {"drop": 1.0}}


def _agent(w, aid: str, **kw):
    kw.setdefault("neighbours", [])
    return w.add_agent(AgentConfig(id=aid, fleet=FLEET, f=0.003, d=0.45, **kw))


def _send_until(ses, key: str, frame: bytes, agent, counter: str, timeout: float = 10.0) -> None:
    """Put ``frame`` (again every 0.2 s: a fresh subscriber may not be routed yet) until
    ``agent.counters[counter]`` has grown by one."""
    n = agent.counters.get(counter, 0) + 1
    end = time.monotonic() + timeout
    while agent.counters.get(counter, 0) < n and time.monotonic() < end:
        ses.put(key, frame, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(lambda: agent.counters.get(counter, 0) >= n, 0.2, poll=0.01)
    assert agent.counters.get(counter, 0) >= n, (counter, dict(agent.counters))


def test_harness_section_is_parsed_and_checked(tmp_path):
    cfg = agent_config({"agent": {"id": "x"}, "harness": {"control": "open", "max_clock_offset_s": 2.0}})
    assert cfg.harness_control == "open" and cfg.max_clock_offset_s == 2.0
    assert agent_config({"agent": {"id": "x"}}).harness_control == "off"   # production default
    with pytest.raises(ConfigError, match="harness.control"):
        agent_config({"agent": {"id": "x"}, "harness": {"control": "yes"}})
    with pytest.raises(ConfigError, match="harness.key_file"):
        agent_config({"agent": {"id": "x"}, "harness": {"control": "signed"}})
    with pytest.raises(ConfigError, match="harness.max_clock_skew_ppm"):
        agent_config({"agent": {"id": "x"}, "harness": {"control": "open", "max_clock_skew_ppm": float("nan")}})
    rel = agent_config({"agent": {"id": "x"}, "harness": {"control": "signed", "key_file": "h.key.pub"}}, tmp_path)
    assert rel.harness_key_file == str(tmp_path / "h.key.pub")


@pytest.mark.timeout(60)
def test_ctl_is_ignored_unless_harness_control_is_enabled(router, worker_factory):
    w = worker_factory(router, "shared")
    a = _agent(w, "off0", neighbours=["n1"])
    ses = open_session(client_factory(router))
    try:
        spec0, nbrs0 = a.faults.spec, list(a.neighbours)
        _send_until(ses, keyexpr.fleet_ctl(FLEET), wire.encode_ctl("faults", time.time_ns(), faults=DROP_ALL), a,
                    "drop_ctl_disabled")
        _send_until(ses, keyexpr.agent_ctl(FLEET, "off0"), wire.encode_ctl("neighbours", time.time_ns(), nbrs=["evil"]),
                    a, "drop_ctl_disabled")
        time.sleep(0.2)
        c = a.counters
        assert c["rx_ctl"] == c["drop_ctl_disabled"] >= 2 and c["rx_dropped"] >= c["rx_ctl"]
        assert c.get("ctl_faults", 0) == 0 and c.get("nbr_list_changes", 0) == 0
        assert a.faults.spec is spec0 and a.neighbours == nbrs0
    finally:
        ses.close()


@pytest.mark.timeout(60)
def test_open_ctl_bounds_clock_faults_and_a_huge_seq_cannot_lock_the_harness_out(router, worker_factory):
    w = worker_factory(router, "shared")
    a = _agent(w, "open0", harness_control="open", max_clock_offset_s=2.0, max_clock_skew_ppm=100.0)
    ses = open_session(client_factory(router))
    key = keyexpr.agent_ctl(FLEET, "open0")
    try:
        # a forged frame numbered 2**62 (today it is accepted and every later harness frame is stale)
        _send_until(ses, key, wire.encode_ctl("faults", 2**62, faults=DROP_ALL), a, "drop_ctl_seq_future")
        assert a.counters.get("ctl_faults", 0) == 0 and not a.faults.enabled
        # clock faults beyond the configured bounds: refused whole, the clock untouched
        for clock in ({"default": {"offset_s": 1e6}}, {"open0": {"skew_ppm": 1e5}}):
            _send_until(ses, key, wire.encode_ctl("faults", time.time_ns(), faults={"clock": clock}), a,
                        "drop_ctl_clock_bound")
        big_group = {"salt": 1, "max": 2**64 - 1, "offset_s": 0.0, "skew_ppm": 5e4}   # via a group rule
        _send_until(ses, key, wire.encode_ctl("faults", time.time_ns(), faults={"clock_groups": [big_group]}), a,
                    "drop_ctl_clock_bound")
        assert a.clock.offset == 0.0 and a.clock.skew == 0.0 and a.counters.get("ctl_faults", 0) == 0
        # the harness's own frame (seq = its Unix time in ns) still applies, within the bounds
        seq = time.time_ns()
        _send_until(ses, key, wire.encode_ctl("faults", seq, faults={"clock": {"open0": {"offset_s": 1.5,
                                                                                        "skew_ppm": 80.0}}}),
                    a, "ctl_faults")
        assert a.clock.offset == 1.5 and a.clock.skew == pytest.approx(8e-5)
        assert a.counters["ctl_faults_seq"] == seq
        tm = wire.decode_telemetry(wire.encode_telemetry(a.telemetry()))
        assert tm["cnt"]["ctl_faults_seq"] == seq   # what the nemesis reads back
    finally:
        ses.close()


@pytest.mark.timeout(60)
def test_signed_ctl_needs_the_harness_key_and_its_own_kind(router, worker_factory, tmp_path):
    hkey = generate_key("ed25519", kid="harness")
    save_key(hkey, tmp_path / "harness.key")
    w = worker_factory(router, "shared")
    # the same key verifies commands too: kinds, not keys, keep a ctl frame from passing as a command
    a = _agent(w, "sig0", harness_control="signed", harness_key_file=str(tmp_path / "harness.key.pub"),
               command_key_file=str(tmp_path / "harness.key.pub"))
    ses = open_session(client_factory(router))
    key = keyexpr.agent_ctl(FLEET, "sig0")
    signer = CommandSigner(hkey, None, FLEET)
    forger = CommandSigner(generate_key("ed25519", kid="harness"), None, FLEET)

    def signed(s, frame: bytes, kind: str = "ctl") -> bytes:
        return s.sign({"frame": frame}, ttl=30.0, kind=kind)
    try:
        frame = wire.encode_ctl("faults", time.time_ns(), faults=DROP_ALL)
        _send_until(ses, key, frame, a, "drop_ctl_rejected")              # a plain frame: no signature
        _send_until(ses, key, signed(forger, frame), a, "ctl_rejected_bad_signature")
        body = {"epoch": time.time(), "speedup": 1.0, "alpha": 0.5, "mode": "desync", "n": 1, "slots": {}}
        _send_until(ses, key, signer.sign(body, ttl=30.0), a, "ctl_rejected_malformed")   # a command
        assert a.counters.get("ctl_faults", 0) == 0 and not a.faults.enabled
        good = signed(signer, frame)
        ses.put(keyexpr.cmd_state(FLEET), good)          # a signed ctl frame is not a command either
        assert wait_for(lambda: a.counters.get("cmd_rejected_malformed", 0) == 1, 5.0), dict(a.counters)
        _send_until(ses, key, good, a, "ctl_faults")
        assert a.faults.enabled and a.faults.spec.default.drop == 1.0
        _send_until(ses, key, good, a, "ctl_rejected_replayed")
        assert a.counters["ctl_faults"] == 1 and a.counters.get("cmd_applied", 0) == 0
        assert a.counters["drop_ctl_rejected"] == sum(v for k, v in a.counters.items()
                                                       if k.startswith("ctl_rejected_"))
    finally:
        ses.close()
