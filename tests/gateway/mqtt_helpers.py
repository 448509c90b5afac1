"""Helpers of the gateway tests: a real Mosquitto broker (Debian's ``/usr/sbin/mosquitto``) on a
free loopback port, with a password file (``mosquitto_passwd``) and the ACL shipped in
``deploy/mosquitto/``, and an MQTT client observing it as Home Assistant would."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

from helpers.zenoh_net import free_port

from tclfleet.fleet.procs import wait_port

ROOT = Path(__file__).resolve().parents[2]
ACL = ROOT / "deploy" / "mosquitto" / "tclfleet.acl"
USERS = {"tclfleet-gateway": "gw-secret", "homeassistant": "ha-secret", "viewer": "viewer-secret"}
MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


class Broker:
    """One mosquitto process; :meth:`restart` keeps the port (and loses what it retained: no persistence)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.port = free_port()
        self.log = folder / "mosquitto.log"
        self.passwd = folder / "passwd"
        for i, (user, pw) in enumerate(USERS.items()):
            subprocess.run(["mosquitto_passwd", "-b"] + ([] if i else ["-c"]) + [str(self.passwd), user, pw],
                           check=True, capture_output=True)
        os.chmod(self.passwd, 0o600)
        self.conf = folder / "mosquitto.conf"
        # `user root`: started as root, mosquitto would otherwise switch to the user "mosquitto",
        # who cannot read the test's 0600 files
        self.conf.write_text(f"user root\nper_listener_settings false\nallow_anonymous false\n"
                             f"password_file {self.passwd}\nacl_file {ACL}\nlistener {self.port} 127.0.0.1\n"
                             f"persistence false\nlog_dest file {self.log}\nlog_type all\n")
        self.proc: subprocess.Popen | None = None

    def start(self) -> Broker:
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        assert wait_port(self.port, timeout=10), f"mosquitto did not listen on {self.port}: {self.log_text()[-2000:]}"
        return self

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()

    def log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def denied_publishes(self, user: str) -> int:
        """Publishes the broker refused by its ACL from the test clients of ``user`` (client ids
        ``test-<user>-…``, :class:`Observer`), as its log tells them."""
        return sum(1 for line in self.log_text().splitlines()
                   if "Denied PUBLISH" in line and f"from test-{user}-" in line)


class Observer:
    """An MQTT client (a real paho client, as Home Assistant would be) keeping every topic's
    latest message and counting messages per topic; reconnects by itself."""

    def __init__(self, port: int, user: str, subscriptions: tuple[str, ...] = ("homeassistant/#", "tclfleet/#")):
        import paho.mqtt.client as mqtt

        self.lock = threading.Lock()
        self.latest: dict[str, bytes] = {}
        self.counts: dict[str, int] = {}
        self.log: list[tuple[float, str, bytes]] = []
        self.connected = threading.Event()
        self.connects = 0
        c = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id=f"test-{user}-{time.time_ns()}")
        c.username_pw_set(user, USERS[user])
        c.reconnect_delay_set(0.2, 2)

        def on_connect(client, userdata, flags, rc, props):
            if not rc.is_failure:
                self.connects += 1
                for s in subscriptions:
                    client.subscribe(s, qos=1)
                self.connected.set()

        def on_disconnect(client, userdata, flags, rc, props):
            self.connected.clear()

        def on_message(client, userdata, msg):
            with self.lock:
                self.latest[msg.topic] = bytes(msg.payload)
                self.counts[msg.topic] = self.counts.get(msg.topic, 0) + 1
                self.log.append((time.monotonic(), msg.topic, bytes(msg.payload)))

        c.on_connect, c.on_disconnect, c.on_message = on_connect, on_disconnect, on_message
        c.connect_async("127.0.0.1", port, keepalive=10)
        c.loop_start()
        self.client = c

    def publish(self, topic: str, payload: str | bytes) -> None:
        self.client.publish(topic, payload, qos=1).wait_for_publish(5)

    def get(self, topic: str) -> bytes | None:
        with self.lock:
            return self.latest.get(topic)

    def topics(self, prefix: str) -> dict[str, bytes]:
        with self.lock:
            return {t: p for t, p in self.latest.items() if t.startswith(prefix)}

    def clear(self) -> None:
        with self.lock:
            self.latest.clear()
            self.counts.clear()
            self.log.clear()

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
