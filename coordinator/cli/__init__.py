"""The coordinator host's offline commands, one module per command: ``tclfleet keys``
(command-signing keys, :mod:`.keys`), ``tclfleet delay`` (:mod:`.delay`), ``tclfleet dnn``
(:mod:`.dnn`), ``tclfleet loadfollow`` (:mod:`.loadfollow`) and ``tclfleet report`` (:mod:`.report`).
The networked coordinator's command is :mod:`coordinator.service_cli`."""

from __future__ import annotations

import argparse

from . import delay, dnn, keys, loadfollow, report

COMMANDS = (keys, delay, dnn, loadfollow, report)   # the --help order


def register(sub: argparse._SubParsersAction) -> None:
    for mod in COMMANDS:
        mod.register(sub)
