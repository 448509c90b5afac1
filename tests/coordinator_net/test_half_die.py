"""Services never half-die (issue 26): a full disk while the coordinator writes its sequence file
(``OSError(ENOSPC)``) is counted, logged and retried; the publishing thread stays alive and commands
flow again once the disk has room. A real coordinator over a real Zenoh router on loopback."""

from __future__ import annotations

import errno
import logging
import threading

from helpers.zenoh_net import client_factory

from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from edge_agent import envelope
from edge_agent.fleetkeys import generate_key
from tclbase import keyexpr
from tclbase.zsession import open_session
from tclfleet.fleet.procs import wait_until as wait_for

FLEET = "hd"


def test_enospc_on_the_seq_file_is_retried_and_the_coordinator_keeps_publishing(fresh_router, tmp_path, monkeypatch,
                                                                                 caplog):
    ep = fresh_router
    client = client_factory(ep)
    seq_file = tmp_path / "coord.seq"
    real = envelope.atomic_write
    failures = {"left": 3, "raised": 0}
    lock = threading.Lock()

    def full_disk(path, data, mode, *a, **kw):
        with lock:
            if str(path) == str(seq_file) and failures["left"] > 0:
                failures["left"] -= 1
                failures["raised"] += 1
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data, mode, *a, **kw)

    got: list[bytes] = []
    sub_sess = open_session(client)
    sub = sub_sess.declare_subscriber(keyexpr.cmd_state(FLEET), lambda s: got.append(bytes(s.payload.to_bytes())))
    coord = Coordinator(CoordinatorConfig(fleet=FLEET, key=generate_key("ed25519", kid="k"), ttl_s=5.0,
                                          resign_every_s=0.3, learn_s=0.1, retry_s=0.2, seq_file=str(seq_file)),
                        client)
    caplog.set_level(logging.WARNING, logger="coordinator.service")
    try:
        monkeypatch.setattr(envelope, "atomic_write", full_disk)
        coord.start()
        assert wait_for(lambda: failures["raised"] == 3, 10)
        # the disk has room again: the same thread signs and publishes again
        assert wait_for(lambda: len(got) >= 3, 10), (len(got), coord.view.counters)
        assert coord._thread.is_alive() and coord.healthy()
        assert coord.view.counters.get("publish_errors") == 3
        assert coord.publish_failing_since is None
        assert int(seq_file.read_text()) == coord.signer.last_seq
        text = caplog.text
        assert "command not published (OSError: [Errno 28]" in text and "commands published again" in text
    finally:
        coord.stop()
        sub.undeclare()
        sub_sess.close()
