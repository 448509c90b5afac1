"""The OpenADR VEN against a real openleadr VTN on loopback (issue 26): ``vtn_ca`` without a VEN client
certificate is honoured (the VTN's TLS certificate is checked against that bundle, not the system's
CAs), and a VEN whose thread hits an unexpected error starts again instead of dying silently."""

from __future__ import annotations

import asyncio
import logging
import ssl
import threading
from datetime import timedelta

import pytest

pytest.importorskip("openleadr")

from helpers.zenoh_net import free_port  # noqa: E402

from coordinator.dispatch import idle_signal  # noqa: E402
from coordinator.openadr_config import VenConfig  # noqa: E402
from coordinator.openadr_ven import VEN  # noqa: E402
from coordinator.regulate import LiveRegulator  # noqa: E402
from coordinator.service import Coordinator  # noqa: E402
from coordinator.service_config import CoordinatorConfig  # noqa: E402
from edge_agent.fleetkeys import generate_key  # noqa: E402
from tclfleet.deploy.certs import make_certs  # noqa: E402
from tclfleet.fleet.procs import wait_until  # noqa: E402


class VTN:
    """An openleadr VTN in its own loop; TLS (server certificate only) when ``pem``/``key`` are given."""

    def __init__(self, pem: str | None = None, key: str | None = None) -> None:
        from openleadr import OpenADRServer

        logging.getLogger("openleadr").setLevel(logging.WARNING)
        self.port = free_port()
        self.tls = pem is not None
        self.loop = asyncio.new_event_loop()
        self.server = OpenADRServer(vtn_id="TLSVTN", http_host="127.0.0.1", http_port=self.port, cert=pem, key=key,
                                    requested_poll_freq=timedelta(seconds=1), show_fingerprint=False,
                                    verify_message_signatures=False, show_server_cert_domain=False)
        if self.tls:
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            ctx.load_cert_chain(pem, key)
            self.server.ssl_context = ctx
        self.server.add_handler("on_create_party_registration", lambda info: ("VEN-" + info["ven_name"], "REG-1"))
        self.server.add_handler("on_register_report", lambda *a, **k: (None, None))
        started = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(started,), daemon=True)
        self.thread.start()
        assert started.wait(10)

    @property
    def url(self) -> str:
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.port}/OpenADR2/Simple/2.0b"

    def _run(self, started: threading.Event) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self.server.run())
        started.set()
        self.loop.run_forever()

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


def _coord() -> Coordinator:
    return Coordinator(CoordinatorConfig(fleet="tls", key=generate_key(kid="t")), lambda: None,
                       regulator=LiveRegulator(idle_signal(), capacity_kW=1.0))


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    make_certs(d / "good", {"vtn": ["127.0.0.1"]})
    make_certs(d / "other", {"x": []})          # another CA: must not vouch for the VTN
    return d


@pytest.mark.timeout(90)
def test_vtn_ca_without_a_client_certificate_is_honoured(pki):
    from openleadr.utils import certificate_fingerprint

    pem, key = str(pki / "good/router-vtn.pem"), str(pki / "good/router-vtn.key")
    fp = certificate_fingerprint((pki / "good/router-vtn.pem").read_bytes())
    vtn = VTN(pem, key)
    good = bad = None
    try:
        c1, c2 = _coord(), _coord()
        good = VEN(c1, VenConfig(vtn_url=vtn.url, ven_name="good", vtn_ca=str(pki / "good/ca.pem"),
                                 vtn_fingerprint=fp, retry_s=0.5, report_s=1)).start()
        bad = VEN(c2, VenConfig(vtn_url=vtn.url, ven_name="bad", vtn_ca=str(pki / "other/ca.pem"),
                                vtn_fingerprint=fp, retry_s=0.5, report_s=1)).start()
        assert good.registered.wait(30) and good.ven_id == "VEN-good", c1.view.counters
        assert wait_until(lambda: c2.view.counters.get("openadr_register_failed", 0) >= 2, 30)
        assert not bad.registered.is_set()
    finally:
        for v in (good, bad):
            if v is not None:
                v.stop()
        vtn.stop()


@pytest.mark.timeout(90)
def test_a_ven_thread_error_is_counted_and_the_ven_starts_again(monkeypatch, caplog):
    vtn = VTN()
    real = VEN._client
    calls = {"n": 0}

    def flaky(self):
        calls["n"] += 1
        if calls["n"] <= 2:
            raise RuntimeError("injected: the client could not be built")
        return real(self)

    monkeypatch.setattr(VEN, "_client", flaky)
    coord = _coord()
    ven = VEN(coord, VenConfig(vtn_url=vtn.url, ven_name="phoenix", insecure=True, retry_s=0.3, report_s=1))
    caplog.set_level(logging.WARNING, logger="coordinator.openadr")
    try:
        ven.start()
        assert ven.registered.wait(30), coord.view.counters
        assert coord.view.counters.get("openadr_errors") == 2
        assert ven._thread.is_alive()
        assert caplog.text.count("OpenADR VEN failed; starting it again") == 2
        assert "runs insecure" in caplog.text
    finally:
        ven.stop()
        vtn.stop()
