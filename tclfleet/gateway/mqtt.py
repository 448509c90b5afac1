"""The MQTT gateway: a fleet's telemetry to Home Assistant, MQTT commands to *signed* operator requests.

Fleet side: one Zenoh session, :class:`coordinator.intake.Intake` for telemetry, liveliness and
hellos (the same validation and counters as the coordinator's). MQTT side: a paho-mqtt v2 client
that reconnects by itself; after every (re)connect it publishes the gateway's status, every
discovery config and every retained state again (a restarted broker without persistence has
forgotten them) and re-subscribes to the command topics.

**What it publishes**: per agent a JSON state and an availability (``online`` while its liveliness
token lives), and the fleet's state (:mod:`tclfleet.gateway.payloads`), under rate limits
(:mod:`tclfleet.gateway.outbox`).

**Commands**: ``set/mode``, ``set/alpha``, ``set/regulate`` (payloads declared in
:mod:`tclbase.schema.gateway`). Who may publish on them is the broker's ACL; the gateway
validates each payload (:func:`tclfleet.gateway.payloads.parse_command`; a malformed one is
dropped, counted ``cmd_malformed`` and answered on ``result``), signs it as an operator request (kind ``req``, :mod:`coordinator.requests`) with its
operator key and asks the coordinator, which verifies it and signs the real fleet command. The
coordinator's reply (ok, or the reason it refused) is published on ``<base>/<fleet>/result``.
The gateway never holds the fleet's command key: MQTT has no unsigned path into the fleet.
A **retained** message on a command topic (the broker re-delivers it on every (re)subscription, so a
stale mode would override later decisions) is never signed: it is ignored, counted
``cmd_retained_ignored`` and logged. ``mqtt://`` (no TLS) with a password to a broker that is not
on loopback is warned about at start: the password crosses the network in clear.

**Never half-dead**: an error in one pass of the fleet thread or in one request of the request
thread is counted (``gateway_errors``, ``request_errors``), logged and the thread goes on; if a
thread ends anyway, :meth:`Gateway.healthy` turns False and ``tclfleet mqtt-gateway`` exits 1 so
its supervisor restarts it.
"""

from __future__ import annotations

import ipaddress
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from edge_agent.fleetkeys import FleetKey
from tclbase import keyexpr

from . import ha, payloads
from .outbox import AGENT, CONTROL, DISCOVERY, FLEET, Outbox
from .payloads import json_bytes

log = logging.getLogger("tclfleet.gateway")

MAX_PENDING_COMMANDS = 64                       # queued MQTT commands beyond this are shed (counted)


@dataclass
class GatewaySettings:
    """What a gateway needs (the CLI builds it from flags and the TOML file).

    Attributes
    ----------
    fleet
        The fleet's name.
    host, port, tls, ca_file
        The broker (``mqtts://`` sets ``tls``; ``ca_file`` None: the system's CAs).
    username, password
        Broker credentials (the password read from a 0600 file by the CLI), or None.
    operator_key
        Ed25519 key that signs operator requests; None makes the gateway read-only (no command
        topics subscribed, no command entities advertised).
    """

    fleet: str
    host: str = "127.0.0.1"
    port: int = 1883
    tls: bool = False
    ca_file: str | None = None
    username: str | None = None
    password: str | None = None
    client_id: str | None = None
    discovery_prefix: str = "homeassistant"
    base_topic: str = "tclfleet"
    keepalive_s: int = 30
    operator_key: FleetKey | None = None
    agent_interval_s: float = 5.0
    budget_per_s: float = 200.0
    fleet_interval_s: float = 2.0
    request_timeout_s: float = 5.0
    request_ttl_s: float = 30.0
    counters_every_s: float = 10.0


class Gateway:
    """Run with :meth:`start` / :meth:`stop` (or as a context manager).

    Parameters
    ----------
    settings : GatewaySettings
    zenoh_config : callable
        Returns a fresh ``zenoh.Config`` (client of the fleet's routers).
    """

    def __init__(self, settings: GatewaySettings, zenoh_config: Callable[[], Any]) -> None:
        from coordinator.intake import Intake
        from tclbase import __version__

        self.s = settings
        self.version = __version__
        self._zcfg = zenoh_config
        self.topics = ha.Topics(settings.fleet, settings.base_topic, settings.discovery_prefix)
        self.counters: Counter[str] = Counter()
        self._clock = threading.Lock()
        self.intake = Intake(settings.fleet, inbox_items=200_000, inbox_bytes=64 << 20)
        self.outbox = Outbox(settings.budget_per_s, self.count)
        self.connected = threading.Event()
        self._resync = threading.Event()
        self._running = False
        self._threads: list[threading.Thread] = []
        self._session = None
        self._decls: list[Any] = []
        self._client = None
        self._commands: queue.Queue = queue.Queue(MAX_PENDING_COMMANDS)
        self._agents: dict[str, bool] = {}        # agents with discovery made -> has a set point
        self.signer = None
        warning = plain_password_warning(settings)
        if warning is not None:
            self.count("mqtt_plain_password_warnings")
            log.warning("%s", warning)
        if settings.operator_key is not None:
            from edge_agent.envelope import CommandSigner

            self.signer = CommandSigner(settings.operator_key, None, settings.fleet)

    # ------------------------------------------------------------------ counting
    def count(self, key: str, n: int = 1) -> None:
        with self._clock:
            self.counters[key] += n

    def stats(self) -> dict[str, int]:
        """The gateway's counters with the intake's (``tm_accepted``, ``tm_drop_<reason>``, ...)."""
        with self._clock:
            out = dict(self.counters)
        with self.intake.lock:
            out.update({f"intake_{k}": v for k, v in self.intake.view.counters.items()})
        out["mqtt_pending"] = self.outbox.pending()
        return out

    def healthy(self) -> bool:
        """False once a thread of the running gateway has ended (the CLI then exits non-zero)."""
        return not self._running or all(th.is_alive() for th in self._threads)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Gateway:
        import paho.mqtt.client as mqtt

        from tclbase.zsession import open_session

        self._session = open_session(self._zcfg)
        self._decls += self.intake.subscribe(self._session)
        s, t = self.s, self.topics
        c = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2,
                        client_id=s.client_id or f"tclfleet-gw-{s.fleet}", protocol=mqtt.MQTTv311)
        if s.username is not None:
            c.username_pw_set(s.username, s.password)
        if s.tls:
            c.tls_set(ca_certs=s.ca_file)
        c.will_set(t.status, "offline", qos=1, retain=True)
        c.reconnect_delay_set(min_delay=0.2, max_delay=5)
        c.on_connect = self._on_connect
        c.on_disconnect = self._on_disconnect
        c.on_message = self._on_message
        self._client = c
        self._offer_fleet_discovery()
        self._running = True
        c.connect_async(s.host, s.port, keepalive=s.keepalive_s)
        c.loop_start()
        for name, target in (("gateway-fleet", self._loop), ("gateway-requests", self._request_loop)):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def stop(self) -> None:
        self._running = False
        try:
            self._commands.put_nowait(None)
        except queue.Full:
            pass
        for th in self._threads:
            th.join(5.0)
        self._threads.clear()
        if self._client is not None:
            try:   # a clean stop says "offline" itself (the will is for crashes)
                self._client.publish(self.topics.status, "offline", qos=1, retain=True).wait_for_publish(2.0)
            except Exception:
                pass
            self._client.disconnect()
            self._client.loop_stop()
            self._client = None
        from tclbase.zsession import close_session

        close_session(self._session, self._decls)
        self._session = None

    def __enter__(self) -> Gateway:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ MQTT callbacks (paho's thread)
    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason_code: Any, properties: Any) -> None:
        if reason_code.is_failure:
            self.count("mqtt_connect_refused")
            log.warning("broker refused the connection: %s", reason_code)
            return
        self.count("mqtt_connects")
        client.publish(self.topics.status, "online", qos=1, retain=True)
        if self.signer is not None:
            client.subscribe(self.topics.commands, qos=1)
        self._resync.set()
        self.connected.set()
        log.info("connected to the broker %s:%s", self.s.host, self.s.port)

    def _on_disconnect(self, client: Any, userdata: Any, flags: Any, reason_code: Any, properties: Any) -> None:
        self.connected.clear()
        if self._running:
            self.count("mqtt_disconnects")
            log.warning("lost the broker (%s); reconnecting", reason_code)

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        """A command: validate here (cheap), queue for the request thread (the query may wait)."""
        self.count("cmd_rx")
        if getattr(msg, "retain", False):
            # re-delivered by the broker at every (re)subscription: a decision of the past, never signed
            self.count("cmd_retained_ignored")
            log.warning("retained command on %s ignored (%d so far): commands must be published without the "
                        "retain flag; clear it with an empty retained message", msg.topic,
                        self.counters["cmd_retained_ignored"])
            return
        try:
            body = payloads.parse_command(self.topics, msg.topic, msg.payload)
        except ValueError as e:
            self.count("cmd_malformed")
            log.warning("malformed command on %s: %s", msg.topic, e)
            self._result(msg.topic, False, "malformed", str(e))
            return
        try:
            self._commands.put_nowait((msg.topic, body))
        except queue.Full:
            self.count("cmd_shed")
            self._result(msg.topic, False, "busy", f"more than {MAX_PENDING_COMMANDS} commands waiting")

    # ------------------------------------------------------------------ commands
    def _request_loop(self) -> None:
        from coordinator.requests import ask

        while self._running:
            item = self._commands.get()
            if item is None:
                break
            topic, body = item
            try:
                self._request(ask, topic, body)
            except Exception as e:   # one request's failure (a full disk, a Zenoh error) never stops the thread
                self.count("request_errors")
                log.exception("gateway: request from %s failed", topic)
                self._result(topic, False, "error", f"{e.__class__.__name__}: {e}"[:200])

    def _request(self, ask: Callable, topic: str, body: dict[str, Any]) -> None:
        try:
            raw = self.signer.sign(body, ttl=self.s.request_ttl_s, kind="req")
        except ValueError as e:   # the body was validated: a bug, but never a crash
            self.count("cmd_unsignable")
            self._result(topic, False, "malformed", str(e))
            return
        self.count("req_sent")
        rep = ask(self._session, self.s.fleet, raw, timeout=self.s.request_timeout_s)
        if rep is None:
            self.count("req_no_reply")
            self._result(topic, False, "no_reply", "no coordinator answered on "
                         f"tclfleet/{self.s.fleet}/coord/request within {self.s.request_timeout_s:g} s")
        elif rep["ok"]:
            self.count("req_acked")
            self._result(topic, True, "", "", rep["seq"])
        else:
            self.count("req_refused_" + rep["reason"])
            self._result(topic, False, rep["reason"], rep["detail"], rep["seq"])

    def _result(self, topic: str, ok: bool, reason: str, detail: str, seq: int = -1) -> None:
        c = self._client
        if c is None:
            return
        try:
            c.publish(self.topics.result, json_bytes({"topic": topic, "ok": ok, "reason": reason, "detail": detail,
                                                 "seq": seq}), qos=1, retain=False)
        except Exception:
            self.count("mqtt_publish_errors")

    # ------------------------------------------------------------------ the fleet side (one thread)
    def _offer_fleet_discovery(self) -> None:
        for topic, cfg in ha.fleet_configs(self.topics, self.version, self.signer is not None).items():
            self.outbox.offer(topic, json_bytes(cfg), True, DISCOVERY)

    def _agent_seen(self, agent: str, tm: dict | None) -> None:
        # discovery waits for the first telemetry frame: it says whether the agent reports a set point
        has_sp = tm is not None and "Ts" in tm
        if tm is None or self._agents.get(agent) == has_sp:
            return
        self._agents[agent] = has_sp
        for topic, cfg in ha.agent_configs(self.topics, agent, self.version, has_sp).items():
            self.outbox.offer(topic, json_bytes(cfg), True, DISCOVERY)

    def fleet_state(self) -> dict[str, Any]:
        """The fleet sensors' JSON state from the intake's view."""
        return payloads.fleet_state(self.intake.sample(), self.intake.live_frames())

    def _publish(self, topic: str, payload: bytes, retain: bool, cls: int) -> bool:
        c = self._client
        if c is None or not self.connected.is_set():
            return False
        try:
            info = c.publish(topic, payload, qos=0 if cls == AGENT else 1, retain=retain)
        except Exception:
            self.count("mqtt_publish_errors")
            return False
        if info.rc != 0:
            self.count("mqtt_publish_errors")
            return False
        self.count("mqtt_published")
        return True

    def _take(self, ev: tuple) -> None:
        kind = ev[0]
        if kind == "alive":
            self.intake.handle(ev)
            agent = keyexpr.agent_of(ev[1], self.s.fleet, "alive")
            if agent is None:
                return
            with self.intake.lock:
                live = agent in self.intake.view.live
            self.outbox.offer(self.topics.agent_availability(agent), b"online" if live else b"offline", True, CONTROL)
        elif kind == "tm":
            tm = self.intake.on_telemetry(ev[1], ev[2], ev[3])
            if tm is not None:
                agent = tm["src"]
                self._agent_seen(agent, tm)
                self.outbox.offer(self.topics.agent_state(agent), json_bytes(payloads.agent_state(tm)), True, AGENT,
                                  self.s.agent_interval_s)
        elif kind == "hello":
            self.intake.handle(ev)

    def _loop(self) -> None:
        self._next = {"fleet": time.monotonic(), "counters": time.monotonic()}
        while self._running:
            try:
                self._pass()
            except Exception:  # a bad frame or a bug in one pass must not stop the gateway
                self.count("gateway_errors")
                log.exception("gateway: pass failed (gateway_errors %d)", self.counters["gateway_errors"])
                time.sleep(0.05)

    def _pass(self) -> None:
        nxt = self._next
        try:
            self._take(self.intake.get(timeout=0.05))
            for _ in range(5000):       # drain what is queued, then publish
                self._take(self.intake.get(timeout=0))
        except queue.Empty:
            pass
        now = time.monotonic()
        if now >= nxt["fleet"]:
            nxt["fleet"] = now + self.s.fleet_interval_s
            self.outbox.offer(self.topics.fleet_state, json_bytes(self.fleet_state()), True, FLEET)
        if self._resync.is_set():
            self._resync.clear()
            self.outbox.resync()
            self.count("mqtt_resyncs")
        if now >= nxt["counters"] and self.connected.is_set():
            nxt["counters"] = now + self.s.counters_every_s
            self.outbox.offer(self.topics.counters, json_bytes(self.stats()), False, FLEET)
        self.outbox.flush(self._publish, now)


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address (names are not resolved: any other name counts as remote)."""
    if host.lower().rstrip(".") in ("localhost", "localhost.localdomain", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def plain_password_warning(s: GatewaySettings) -> str | None:
    """The warning for a password sent in clear (``mqtt://`` to a broker off loopback), else None."""
    if s.tls or s.password is None or is_loopback(s.host):
        return None
    return (f"mqtt://{s.host}:{s.port} is not TLS and not on loopback: the broker password of {s.username!r} "
            "crosses the network in clear; use mqtts:// (deploy/mosquitto/ shows a TLS listener)")
