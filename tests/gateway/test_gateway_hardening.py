"""The MQTT gateway hardened (issue 26), against a real Mosquitto on loopback, a real Zenoh router and a
real coordinator: a retained command (re-delivered by the broker at every subscription) is never
signed but ignored and counted; an error in a pass of the fleet thread or in one request is counted
and logged and both threads go on; a password over plain MQTT to a broker off loopback is warned about."""

from __future__ import annotations

import json
import logging
import time

import pytest
from helpers.zenoh_net import client_factory
from mqtt_helpers import USERS, Observer

import coordinator.requests
from coordinator.requests import load_operator_keys
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent.fleetkeys import generate_key, save_key
from tclfleet.fleet.procs import wait_until as wait_for
from tclfleet.gateway.mqtt import Gateway, GatewaySettings, plain_password_warning

FLEET = "gwh"


@pytest.fixture(scope="module")
def fleet(router, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gwh")
    ep = router
    client = client_factory(ep)
    fleet_key, op_key = generate_key(kid="fleet"), generate_key(kid="gw-op")
    save_key(op_key, tmp / "op.key")
    coord = Coordinator(CoordinatorConfig(fleet=FLEET, key=fleet_key, ttl_s=10.0, resign_every_s=1.0, learn_s=0.1),
                        client, operators=load_operator_keys([tmp / "op.key.pub"], fleet_key)).start()
    yield {"coord": coord, "client": client, "op_key": op_key}
    coord.stop()


def _gateway(fleet, broker) -> Gateway:
    return Gateway(GatewaySettings(fleet=FLEET, port=broker.port, username="tclfleet-gateway",
                                   password=USERS["tclfleet-gateway"], operator_key=fleet["op_key"],
                                   fleet_interval_s=0.2, counters_every_s=0.5), fleet["client"])


def _results(ha, t0):
    with ha.lock:
        return [json.loads(p) for ts, t, p in ha.log if ts >= t0 and t.endswith("/result")]


def test_a_retained_command_is_ignored_and_counted_a_live_one_obeyed(fleet, broker, caplog):
    coord = fleet["coord"]
    ha = Observer(broker.port, "homeassistant", subscriptions=(f"tclfleet/{FLEET}/#",))
    gw = None
    caplog.set_level(logging.WARNING, logger="tclfleet.gateway")
    try:
        assert ha.connected.wait(10)
        topics = _gateway(fleet, broker).topics
        # yesterday's decision, left retained on the broker: delivered to the gateway when it subscribes
        ha.client.publish(topics.set_mode, "sync", qos=1, retain=True).wait_for_publish(5)
        accepted = coord.view.counters.get("req_accepted", 0)
        gw = _gateway(fleet, broker).start()
        assert wait_for(lambda: gw.stats().get("cmd_retained_ignored", 0) == 1, 15), gw.stats()
        time.sleep(1.5)
        assert coord.mode == "desync" and coord.view.counters.get("req_accepted", 0) == accepted
        assert gw.stats().get("req_sent", 0) == 0
        assert "retained command on tclfleet/gwh/set/mode ignored" in caplog.text
        # every re-subscription re-delivers it: still ignored, counted again
        gw._client.subscribe(gw.topics.commands, qos=1)
        assert wait_for(lambda: gw.stats().get("cmd_retained_ignored", 0) == 2, 15), gw.stats()
        assert coord.mode == "desync"
        # a live command is obeyed
        t0 = time.monotonic()
        ha.publish(gw.topics.set_mode, "sync")
        assert wait_for(lambda: any(r["ok"] for r in _results(ha, t0)), 15), _results(ha, t0)
        assert wait_for(lambda: coord.mode == "sync", 10)
        ha.publish(gw.topics.set_mode, "desync")
        assert wait_for(lambda: coord.mode == "desync", 15)
    finally:
        ha.client.publish(topics.set_mode, b"", qos=1, retain=True).wait_for_publish(5)   # clear it
        ha.close()
        if gw is not None:
            gw.stop()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")   # the SystemExit at the end
def test_errors_in_the_fleet_pass_or_a_request_are_counted_and_the_threads_go_on(fleet, broker, monkeypatch, caplog):
    coord = fleet["coord"]
    real_state, real_ask = Gateway.fleet_state, coordinator.requests.ask
    left = {"state": 3, "ask": 1}

    def bad_state(self):
        if left["state"] > 0:
            left["state"] -= 1
            raise OSError(28, "No space left on device")
        return real_state(self)

    def bad_ask(*a, **kw):
        if left["ask"] > 0:
            left["ask"] -= 1
            raise RuntimeError("injected: the query failed")
        return real_ask(*a, **kw)

    monkeypatch.setattr(Gateway, "fleet_state", bad_state)
    monkeypatch.setattr(coordinator.requests, "ask", bad_ask)
    caplog.set_level(logging.ERROR, logger="tclfleet.gateway")
    ha = Observer(broker.port, "homeassistant", subscriptions=(f"tclfleet/{FLEET}/#",))
    gw = _gateway(fleet, broker).start()
    try:
        assert ha.connected.wait(10) and gw.connected.wait(10)
        assert wait_for(lambda: gw.stats().get("gateway_errors", 0) == 3, 10), gw.stats()
        # the fleet thread goes on: the fleet's state reaches the broker after the failed passes
        assert wait_for(lambda: ha.get(gw.topics.fleet_state) is not None, 10)
        t0 = time.monotonic()
        ha.publish(gw.topics.set_mode, "sync")
        assert wait_for(lambda: len(_results(ha, t0)) == 1, 15)
        r = _results(ha, t0)[0]
        assert r["ok"] is False and r["reason"] == "error" and "injected" in r["detail"]
        assert gw.stats().get("request_errors") == 1
        ha.publish(gw.topics.set_mode, "sync")          # the request thread still serves
        assert wait_for(lambda: len(_results(ha, t0)) == 2 and _results(ha, t0)[1]["ok"], 15), _results(ha, t0)
        assert wait_for(lambda: coord.mode == "sync", 10)
        assert gw.healthy()
        assert "gateway: pass failed" in caplog.text and "gateway: request from" in caplog.text
        # a thread that ends anyway (here: SystemExit escapes the guard) shows in healthy(): the CLI exits 1
        monkeypatch.setattr(Gateway, "fleet_state", lambda self: (_ for _ in ()).throw(SystemExit(3)))
        assert wait_for(lambda: not gw.healthy(), 10)
    finally:
        ha.publish(f"tclfleet/{FLEET}/set/mode", "desync")
        ha.close()
        gw.stop()


def test_plain_mqtt_with_a_password_off_loopback_is_warned_about(fleet, caplog):
    caplog.set_level(logging.WARNING, logger="tclfleet.gateway")
    s = GatewaySettings(fleet=FLEET, host="broker.example.net", username="gw", password="secret")
    Gateway(s, fleet["client"])                       # built, not started: nothing connects
    assert "not TLS and not on loopback" in caplog.text and "in clear" in caplog.text
    assert plain_password_warning(s) is not None
    for host in ("127.0.0.1", "localhost", "::1", "127.8.9.10"):
        assert plain_password_warning(GatewaySettings(fleet=FLEET, host=host, password="x")) is None
    assert plain_password_warning(GatewaySettings(fleet=FLEET, host="10.1.2.3", password="x")) is not None
    assert plain_password_warning(GatewaySettings(fleet=FLEET, host="broker.lan", password="x", tls=True)) is None
    assert plain_password_warning(GatewaySettings(fleet=FLEET, host="broker.lan")) is None     # no password
