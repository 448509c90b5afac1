"""The MQTT gateway against real parts only: Mosquitto (password file + the shipped ACL) on a free
loopback port, a Zenoh router, a small fleet of agents and a coordinator that trusts the gateway's
operator key. Checks: discovery conforms to Home Assistant's schema; state matches the telemetry;
an allowed user's command changes the fleet's mode; a denied user's command and malformed payloads
change nothing and are counted; the gateway survives a broker restart; publishing is rate-limited."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
from ha_schema import validate
from helpers.zenoh_net import client_factory
from mqtt_helpers import USERS, Observer

from coordinator.requests import load_operator_keys
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent import wire
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.law import LawConfig
from edge_agent.worker import Worker
from tclbase import keyexpr
from tclbase.zsession import open_session
from tclfleet.fleet.procs import wait_until as wait_for
from tclfleet.gateway.mqtt import Gateway, GatewaySettings
from tclfleet.gateway.payloads import agent_state

FLEET = "gw"
N = 4
INTERVAL = 1.0   # per-agent state interval of the gateway under test, s


@pytest.fixture(scope="module")
def net(router, broker, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gw")
    ep = router
    client = client_factory(ep)
    fleet_key, op_key = generate_key(kid="fleet"), generate_key(kid="gateway-op")
    save_key(fleet_key, tmp / "fleet.key")
    save_key(op_key, tmp / "op.key")
    coord = Coordinator(CoordinatorConfig(fleet=FLEET, key=fleet_key, speedup=50.0, ttl_s=10.0, resign_every_s=1.0),
                        client, operators=load_operator_keys([tmp / "op.key.pub"], fleet_key)).start()
    w = Worker(client, session_mode="shared").start()
    law = LawConfig(dt=1.0, samples_per_tick=10)
    agents = [w.add_agent(AgentConfig(id=f"g{i}" if i else "g.0", fleet=FLEET,
                                      neighbours=[f"g{j}" if j else "g.0" for j in ((i + 1) % N, (i - 1) % N)],
                                      f=0.003 + 1e-5 * i, d=0.45, Ts=24.0 + i, law=law, speedup=50.0,
                                      telemetry_hz=4.0, command_key_file=str(tmp / "fleet.key.pub")))
              for i in range(N)]
    # every telemetry frame the fleet sends, heard independently of the gateway
    frames: dict[str, list[dict]] = {a.id: [] for a in agents}
    lock = threading.Lock()
    sess = open_session(client)

    def on_tm(sample):
        try:
            tm = wire.decode_telemetry(sample.payload.to_bytes())
        except wire.Drop:
            return
        with lock:
            frames.setdefault(tm["src"], []).append(tm)
    sub = sess.declare_subscriber(keyexpr.telemetry_all(FLEET), on_tm)
    gw = Gateway(GatewaySettings(fleet=FLEET, port=broker.port, username="tclfleet-gateway",
                                 password=USERS["tclfleet-gateway"], operator_key=op_key, agent_interval_s=INTERVAL,
                                 budget_per_s=50.0, fleet_interval_s=0.5, counters_every_s=1.0), client).start()
    ha = Observer(broker.port, "homeassistant")
    yield {"coord": coord, "agents": agents, "gw": gw, "ha": ha, "frames": frames, "lock": lock, "broker": broker,
           "client": client, "tmp": tmp, "ep": ep, "worker": w}
    ha.close()
    gw.stop()
    sub.undeclare()
    sess.close()
    w.stop()
    coord.stop()


def _json(raw):
    return None if raw is None else json.loads(raw)


def _fleet_state(net):
    return _json(net["ha"].get(net["gw"].topics.fleet_state))


def _all_discovered(net):
    configs = net["ha"].topics("homeassistant/")
    return len([t for t in configs if "/climate/" in t]) == N and len([t for t in configs if "/sensor/" in t]) == N + 4


def test_discovery_payloads_conform_to_home_assistants_schema(net):
    ha = net["ha"]
    assert wait_for(lambda: _all_discovered(net), 30), sorted(ha.topics("homeassistant/"))
    configs = {t: json.loads(p) for t, p in ha.topics("homeassistant/").items()}
    problems = {t: validate(t, c) for t, c in configs.items()}
    assert all(not p for p in problems.values()), {t: p for t, p in problems.items() if p}
    kinds = sorted(t.split("/")[1] for t in configs)
    assert kinds.count("climate") == N and kinds.count("select") == 1 and kinds.count("number") == 1
    assert kinds.count("switch") == 1
    uids = [c["unique_id"] for c in configs.values()]
    assert len(set(uids)) == len(uids)
    climate = next(c for t, c in configs.items() if "/climate/" in t and "g1" in c["unique_id"])
    assert climate["temperature_state_topic"] == climate["current_temperature_topic"]
    assert "mode_command_topic" not in climate and "temperature_command_topic" not in climate
    assert climate["availability"][1]["topic"].endswith("/agent/g1/availability")
    # the agent named g.0 gets an object id HA accepts, distinct from a g_0
    assert any("g_0_" in t for t in configs)


def test_the_validator_rejects_what_home_assistant_would(net):
    ha = net["ha"]
    assert wait_for(lambda: _all_discovered(net), 30)
    configs = {t: json.loads(p) for t, p in ha.topics("homeassistant/").items()}
    power_t = next(t for t in configs if t.endswith("_power/config"))
    climate_t = next(t for t in configs if "/climate/" in t)
    power, climate = configs[power_t], configs[climate_t]
    bad = [
        (power_t, {k: v for k, v in power.items() if k != "state_topic"}, "state_topic: required"),
        (power_t, {**power, "unit_of_measurement": "kWh"}, "not a unit of device_class 'power'"),
        (power_t, {**power, "state_class": "sometimes"}, "state_class"),
        (power_t, {**power, "colour": "red"}, "colour: not a configuration variable"),
        (power_t, {**power, "availability_topic": "x/y"}, "not both"),
        (power_t, {k: v for k, v in power.items() if k != "unique_id"}, "unique_id"),
        (climate_t, {**climate, "modes": ["auto", "cooling"]}, "modes"),
        (climate_t, {**climate, "precision": 0.01}, "precision"),
        (climate_t, {**climate, "action_topic": "a/+/b"}, "action_topic"),
        (climate_t, {**climate, "device": {"name": "x"}}, "identifiers"),
        ("homeassistant/climate/has space/config", climate, "topic"),
    ]
    for topic, payload, needle in bad:
        found = validate(topic, payload)
        assert any(needle in p for p in found), (needle, found)
    # abbreviations are expanded as HA does: an abbreviated payload is the same payload
    abbreviated = {("stat_t" if k == "state_topic" else "uniq_id" if k == "unique_id" else k): v for k, v in power.items()}
    assert validate(power_t, abbreviated) == []


def test_state_matches_the_fleets_telemetry(net):
    gw, ha, agents = net["gw"], net["ha"], net["agents"]
    assert wait_for(lambda: all(ha.get(gw.topics.agent_state(a.id)) for a in agents), 30)
    assert wait_for(lambda: all(a.mode == "desync" for a in agents), 20)
    time.sleep(2 * INTERVAL)
    for a in agents:
        st = _json(ha.get(gw.topics.agent_state(a.id)))
        with net["lock"]:
            heard = [agent_state(tm) for tm in net["frames"][a.id]]
        assert st in heard, (a.id, st, heard[-3:])           # exactly what one of its frames said
        assert st["Ts"] == a.cfg.Ts and st["mode"] == a.mode == "desync" and st["hvac"] == "auto"
        assert st["action"] in ("cooling", "idle") and st["P"] in (0.0, round(a.cfg.P, 2))
        assert ha.get(gw.topics.agent_availability(a.id)) == b"online"
    assert wait_for(lambda: (_fleet_state(net) or {}).get("live") == N, 10)
    fs = _fleet_state(net)
    assert fs["mode"] == "desync" and math.isclose(fs["alpha"], round(2 * math.pi / N, 4))
    assert 0.0 <= fs["p_agg"] <= sum(a.cfg.P for a in agents) + 1e-9
    assert ha.get(gw.topics.status) == b"online"
    # P_agg over time: each sample is a sum of whole units of P (eq. (2)), never a fraction
    assert abs(fs["p_agg"] / agents[0].cfg.P - round(fs["p_agg"] / agents[0].cfg.P)) < 0.05


def _result_after(ha, t0, topic):
    with ha.lock:
        for ts, tp, payload in ha.log:
            if ts >= t0 and tp.endswith("/result"):
                r = json.loads(payload)
                if r["topic"] == topic:
                    return r
    return None


def test_a_command_from_an_allowed_user_changes_the_fleets_mode(net):
    gw, ha, agents, coord = net["gw"], net["ha"], net["agents"], net["coord"]
    assert ha.connected.wait(10) and wait_for(lambda: gw.connected.is_set(), 10)
    assert wait_for(lambda: all(a.mode == "desync" for a in agents), 20)
    acked = gw.stats().get("req_acked", 0)
    t0 = time.monotonic()
    ha.publish(gw.topics.set_mode, "sync")
    assert wait_for(lambda: _result_after(ha, t0, gw.topics.set_mode) is not None, 15)
    assert _result_after(ha, t0, gw.topics.set_mode)["ok"] is True
    assert wait_for(lambda: all(a.mode == "sync" for a in agents), 15)
    assert wait_for(lambda: (_fleet_state(net) or {}).get("mode") == "sync", 10)
    assert coord.view.counters.get("req_accepted", 0) >= 1 and gw.stats()["req_acked"] == acked + 1
    ha.publish(gw.topics.set_mode, '{"mode": "desync", "alpha": 0.5}')
    assert wait_for(lambda: all(a.mode == "desync" and math.isclose(a.alpha, 0.5) for a in agents), 15)
    ha.publish(gw.topics.set_alpha, "auto")
    assert wait_for(lambda: all(math.isclose(a.alpha, 2 * math.pi / N) for a in agents), 15)
    # regulation: this coordinator has no signal, and says so on the result topic
    t1 = time.monotonic()
    ha.publish(gw.topics.set_regulate, "ON")
    assert wait_for(lambda: _result_after(ha, t1, gw.topics.set_regulate) is not None, 15)
    r = _result_after(ha, t1, gw.topics.set_regulate)
    assert r["ok"] is False and r["reason"] == "no_regulator"
    assert gw.stats().get("req_refused_no_regulator", 0) == 1


def test_a_denied_user_or_a_malformed_payload_changes_nothing_and_is_counted(net, broker):
    gw, ha, agents, coord = net["gw"], net["ha"], net["agents"], net["coord"]
    assert wait_for(lambda: all(a.mode == "desync" and math.isclose(a.alpha, 2 * math.pi / N) for a in agents), 20)
    viewer = Observer(broker.port, "viewer", subscriptions=())
    try:
        assert viewer.connected.wait(10)
        rx, denied = gw.stats().get("cmd_rx", 0), broker.denied_publishes("viewer")
        accepted = coord.view.counters.get("req_accepted", 0)
        viewer.publish(gw.topics.set_mode, "thermostat")
        viewer.publish(gw.topics.set_alpha, "1.0")
        # the broker refuses them (its log), the gateway never hears them
        assert wait_for(lambda: broker.denied_publishes("viewer") >= denied + 2, 10), broker.log_text()[-1500:]
    finally:
        viewer.close()
    malformed = gw.stats().get("cmd_malformed", 0)
    t0 = time.monotonic()
    bad = [(gw.topics.set_mode, "bogus"), (gw.topics.set_mode, '{"mode": "sync", "alpha": 9}'),
           (gw.topics.set_mode, '{"mode": '), (gw.topics.set_alpha, "nan"), (gw.topics.set_alpha, "-0.5"),
           (gw.topics.set_regulate, "maybe"), (gw.topics.set_mode, b"\xff\xfe"), (gw.topics.set_mode, "x" * 300)]
    for topic, payload in bad:
        ha.publish(topic, payload)
    assert wait_for(lambda: gw.stats().get("cmd_malformed", 0) == malformed + len(bad), 15), gw.stats()
    assert wait_for(lambda: len([1 for ts, t, p in list(ha.log) if ts >= t0 and t.endswith("/result")]) >= len(bad), 10)
    with ha.lock:
        results = [json.loads(p) for ts, t, p in ha.log if ts >= t0 and t.endswith("/result")]
    assert all(r["ok"] is False and r["reason"] == "malformed" for r in results), results
    assert any("alpha" in r["detail"] for r in results)
    time.sleep(1.5)   # more than a re-sign period
    assert gw.stats().get("cmd_rx", 0) == rx + len(bad)      # nothing of the viewer's arrived
    assert coord.view.counters.get("req_accepted", 0) == accepted
    assert all(a.mode == "desync" and math.isclose(a.alpha, 2 * math.pi / N) for a in agents)


def test_publishing_is_rate_limited_per_agent(net):
    gw, ha, agents = net["gw"], net["ha"], net["agents"]
    t0 = time.monotonic()
    time.sleep(6.0)
    with ha.lock:
        per_agent = {a.id: [ts for ts, t, _ in ha.log if ts >= t0 and t == gw.topics.agent_state(a.id)]
                     for a in agents}
    st = gw.stats()
    for aid, times in per_agent.items():
        assert 3 <= len(times) <= 6 / INTERVAL + 1, (aid, len(times))   # telemetry at 4 Hz, states ≤ 1 Hz
        gaps = [b - a for a, b in zip(times, times[1:])]
        assert min(gaps) > INTERVAL * 0.7, (aid, gaps)                    # arrival jitter allowed
    assert st["mqtt_held_interval"] > 0 and st["mqtt_coalesced"] > 0
    # the counters the gateway publishes are there too
    assert _json(ha.get(gw.topics.counters))["mqtt_published"] > 0


def test_the_gateway_survives_a_broker_restart(net, broker):
    gw, ha, agents = net["gw"], net["ha"], net["agents"]
    assert wait_for(lambda: _all_discovered(net), 30)
    connects = gw.stats()["mqtt_connects"]
    broker.restart()                      # no persistence: the broker forgot every retained message
    ha.clear()
    assert wait_for(lambda: gw.stats()["mqtt_connects"] > connects and gw.connected.is_set(), 30), gw.stats()
    assert ha.connected.wait(30)
    # discovery and the retained states are back (only the gateway can have put them there again)
    assert wait_for(lambda: _all_discovered(net), 30), sorted(ha.topics("homeassistant/"))
    assert wait_for(lambda: all(ha.get(gw.topics.agent_state(a.id)) for a in agents), 20)
    assert wait_for(lambda: ha.get(gw.topics.status) == b"online", 10)
    assert gw.stats()["mqtt_disconnects"] >= 1 and gw.stats()["mqtt_resyncs"] >= 2
    # and it still takes commands
    t0 = time.monotonic()
    ha.publish(gw.topics.set_mode, "desync")
    assert wait_for(lambda: (_result_after(ha, t0, gw.topics.set_mode) or {}).get("ok") is True, 15)


def test_an_agent_that_leaves_becomes_unavailable(net):
    gw, ha, agents = net["gw"], net["ha"], net["agents"]
    gone = agents[-1]
    assert wait_for(lambda: ha.get(gw.topics.agent_availability(gone.id)) == b"online", 20)
    net["worker"].remove_agent(gone.id)     # its liveliness token goes with it
    assert wait_for(lambda: ha.get(gw.topics.agent_availability(gone.id)) == b"offline", 15)
    assert wait_for(lambda: (_fleet_state(net) or {}).get("live") == N - 1, 15)
    assert all(ha.get(gw.topics.agent_availability(a.id)) == b"online" for a in agents[:-1])
