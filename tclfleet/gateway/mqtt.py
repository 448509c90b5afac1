"""The MQTT gateway: a fleet's telemetry to Home Assistant, MQTT commands to *signed* operator requests.

Fleet side: one Zenoh session, :class:`coordinator.intake.Intake` for telemetry, liveliness and
hellos (the same validation and counters as the coordinator's). MQTT side: a paho-mqtt v2 client
that reconnects by itself; after every (re)connect it publishes the gateway's status, every
discovery config and every retained state again (a restarted broker without persistence has
forgotten them) and re-subscribes to the command topics.

**What it publishes** (topics: :class:`tclfleet.gateway.ha.Topics`, under ``<base>/<fleet>/``):
per agent a JSON state ``{hvac, mode, T, Ts, action, P}`` and an availability (``online`` while its
liveliness token lives); for the fleet ``{live, reporting, p_agg, cap_up, cap_down, mode, alpha}``
(``mode``/``alpha``: what most live agents report running; ``cap_*``: the median capacity the
agents offer, :meth:`coordinator.regulate.LiveRegulator.offer`; ``null`` while unknown).

**Rate limits** (10,000 agents must not flood a broker; :class:`Outbox`): a message is queued only
when its payload differs from the last one sent on its topic (temperatures rounded to 0.1 °C,
power to 0.01 kW); a newer payload replaces a queued one (*coalesced*); an agent's state goes out
at most once per ``agent_interval_s``; and the whole gateway sends at most ``budget_per_s``
messages per second (a token bucket of one second's worth), discovery and availability first.
Counters: ``mqtt_published``, ``mqtt_unchanged``, ``mqtt_coalesced``, ``mqtt_held_interval``,
``mqtt_held_budget`` (each change held counted once), ``mqtt_publish_errors``.

**Commands**: ``set/mode``, ``set/alpha``, ``set/regulate`` (payloads declared in
:mod:`tclbase.schema.gateway`). Who may publish on them is the broker's ACL; the gateway
validates each payload (a malformed one is dropped, counted ``cmd_malformed`` and answered on
``result``), signs it as an operator request (kind ``req``, :mod:`coordinator.requests`) with its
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
import json
import logging
import math
import queue
import statistics
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from edge_agent.fleetkeys import FleetKey
from tclbase import keyexpr

from . import ha

log = logging.getLogger("tclfleet.gateway")

CONTROL, DISCOVERY, FLEET, AGENT = 0, 1, 2, 3   # publishing classes, in priority order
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


class Outbox:
    """Latest-payload-per-topic publishing under a per-topic interval and a global budget.

    ``offer`` records what a topic should show; ``due`` picks what may go out now. Nothing is
    sent twice unless the broker may have forgotten it (:meth:`resync` after a reconnect)."""

    def __init__(self, budget_per_s: float, count: Callable[[str, int], None]) -> None:
        self.rate = float(budget_per_s)
        self.burst = max(1.0, self.rate)          # one second's worth
        self.tokens = self.burst
        self._t = time.monotonic()
        self.count = count
        self.want: dict[str, tuple[bytes, bool, int, float]] = {}   # topic -> (payload, retain, cls, interval)
        self.sent: dict[str, bytes] = {}
        self.sent_at: dict[str, float] = {}
        self.dirty: list[dict[str, None]] = [{} for _ in range(4)]  # per class, oldest first
        self.held: set[str] = set()               # topics whose current change was counted as held

    def offer(self, topic: str, payload: bytes, retain: bool = True, cls: int = AGENT, interval: float = 0.0) -> None:
        pending = topic in self.dirty[cls]
        if self.sent.get(topic) == payload:
            if pending:                            # changed and changed back before it went out
                del self.dirty[cls][topic]
                self.held.discard(topic)
                self.count("mqtt_coalesced", 1)
            else:
                self.count("mqtt_unchanged", 1)
            self.want[topic] = (payload, retain, cls, interval)
            return
        if pending:
            if self.want[topic][0] != payload:
                self.count("mqtt_coalesced", 1)    # a newer payload replaces the queued one
        else:
            self.dirty[cls][topic] = None
        self.want[topic] = (payload, retain, cls, interval)

    def forget(self, topic: str) -> None:
        """Stop showing ``topic`` (nothing is sent; a retained message stays on the broker)."""
        w = self.want.pop(topic, None)
        if w is not None:
            self.dirty[w[2]].pop(topic, None)
        self.sent.pop(topic, None)
        self.sent_at.pop(topic, None)

    def resync(self) -> None:
        """The broker may have lost everything: every retained topic is due again."""
        self.sent.clear()
        self.sent_at.clear()
        self.held.clear()
        for topic, (_p, retain, cls, _i) in self.want.items():
            if retain:
                self.dirty[cls][topic] = None

    def pending(self) -> int:
        return sum(len(d) for d in self.dirty)

    def flush(self, publish: Callable[[str, bytes, bool, int], bool], now: float | None = None) -> int:
        """Send what is due through ``publish(topic, payload, retain, cls) -> sent?``; returns how many."""
        now = time.monotonic() if now is None else now
        self.tokens = min(self.burst, self.tokens + (now - self._t) * self.rate)
        self._t = now
        n = 0
        for cls, dirty in enumerate(self.dirty):
            for topic in list(dirty):
                payload, retain, _c, interval = self.want[topic]
                if interval > 0 and now - self.sent_at.get(topic, -math.inf) < interval:
                    if topic not in self.held:
                        self.held.add(topic)
                        self.count("mqtt_held_interval", 1)
                    continue
                if self.tokens < 1.0:
                    # budget spent: count what waits (once per change), keep the order for next time
                    for rest in [t for d in self.dirty[cls:] for t in d]:
                        if rest not in self.held:
                            self.held.add(rest)
                            self.count("mqtt_held_budget", 1)
                    return n
                if not publish(topic, payload, retain, cls):
                    return n                        # not connected (any more): try again later
                self.tokens -= 1.0
                del dirty[topic]
                self.held.discard(topic)
                self.sent[topic] = payload
                self.sent_at[topic] = now
                n += 1
        return n


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def _r(x: float, nd: int) -> float:
    return round(float(x), nd)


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
            body = self.parse_command(msg.topic, msg.payload)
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
    def parse_command(self, topic: str, payload: bytes) -> dict[str, Any]:
        """The request body for an MQTT command; ``ValueError`` naming the field if it is malformed."""
        import msgspec

        from tclbase.schema import SchemaError, convert
        from tclbase.schema.gateway import AlphaCommand, ModeCommand, RegulateCommand

        t = self.topics
        if len(payload) > 256:
            raise ValueError(f"payload of {len(payload)} bytes (at most 256)")
        try:
            text = bytes(payload).decode("utf-8").strip()
        except UnicodeDecodeError:
            raise ValueError("payload is not UTF-8 text") from None
        via = f"mqtt:{topic}"[:128]
        try:
            if topic == t.set_mode:
                doc = msgspec.json.decode(text) if text.startswith("{") else {"mode": text}
                m = convert(doc, ModeCommand, "set/mode")
                body = {"op": "mode", "mode": m.mode, "via": via}
                if m.alpha is not msgspec.UNSET:
                    body["alpha"] = float(m.alpha)
                return body
            if topic == t.set_alpha:
                val: Any = text if text == "auto" else _number(text)
                a = convert({"alpha": val}, AlphaCommand, "set/alpha")
                return {"op": "alpha", "alpha": -1.0 if a.alpha == "auto" else float(a.alpha), "via": via}
            if topic == t.set_regulate:
                on = {"ON": True, "OFF": False}.get(text.upper(), text)
                r = convert({"on": on}, RegulateCommand, "set/regulate")
                return {"op": "regulate", "on": r.on, "via": via}
        except (SchemaError, msgspec.DecodeError) as e:
            raise ValueError(str(e)) from None
        raise ValueError(f"no command topic {topic!r}")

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
            c.publish(self.topics.result, _json({"topic": topic, "ok": ok, "reason": reason, "detail": detail,
                                                 "seq": seq}), qos=1, retain=False)
        except Exception:
            self.count("mqtt_publish_errors")

    # ------------------------------------------------------------------ the fleet side (one thread)
    def _offer_fleet_discovery(self) -> None:
        for topic, cfg in ha.fleet_configs(self.topics, self.version, self.signer is not None).items():
            self.outbox.offer(topic, _json(cfg), True, DISCOVERY)

    def _agent_seen(self, agent: str, tm: dict | None) -> None:
        # discovery waits for the first telemetry frame: it says whether the agent reports a set point
        has_sp = tm is not None and "Ts" in tm
        if tm is None or self._agents.get(agent) == has_sp:
            return
        self._agents[agent] = has_sp
        for topic, cfg in ha.agent_configs(self.topics, agent, self.version, has_sp).items():
            self.outbox.offer(topic, _json(cfg), True, DISCOVERY)

    def agent_state(self, tm: dict) -> dict[str, Any]:
        """The JSON state of one agent from its telemetry frame."""
        st = {"hvac": ha.hvac_mode(tm["mode"]), "mode": tm["mode"], "T": _r(tm["T"], 1),
              "action": "cooling" if tm["s"] == 1 else "idle", "P": _r(tm["P"], 2)}
        if "Ts" in tm:
            st["Ts"] = _r(tm["Ts"], 1)
        return st

    def fleet_state(self) -> dict[str, Any]:
        """The fleet sensors' JSON state from the intake's view."""
        from coordinator.regulate import LiveRegulator

        sample = self.intake.sample()
        frames = self.intake.live_frames()
        offer = LiveRegulator.offer([list(tm["offer"]) for tm in frames])
        modes = Counter(tm["mode"] for tm in frames)
        mode = modes.most_common(1)[0][0] if modes else None
        alphas = [tm["alpha"] for tm in frames if tm["mode"] == mode]
        return {"live": sample["n_live"], "reporting": sample["n_reporting"], "p_agg": _r(sample["p_agg"], 2),
                "cap_up": None if offer is None else _r(offer[0], 2),
                "cap_down": None if offer is None else _r(offer[1], 2),
                "mode": mode, "alpha": _r(statistics.median(alphas), 4) if alphas else None}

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
                self.outbox.offer(self.topics.agent_state(agent), _json(self.agent_state(tm)), True, AGENT,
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
            self.outbox.offer(self.topics.fleet_state, _json(self.fleet_state()), True, FLEET)
        if self._resync.is_set():
            self._resync.clear()
            self.outbox.resync()
            self.count("mqtt_resyncs")
        if now >= nxt["counters"] and self.connected.is_set():
            nxt["counters"] = now + self.s.counters_every_s
            self.outbox.offer(self.topics.counters, _json(self.stats()), False, FLEET)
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


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"alpha: expected a number of radians or 'auto', got {text[:40]!r}") from None
    if not math.isfinite(v):
        raise ValueError("alpha: must be finite")
    return v
