"""The coordinator host's offline commands, one module per command: ``tclfleet keys``
(command-signing keys, :mod:`.keys`), ``tclfleet delay`` (:mod:`.delay`), ``tclfleet dnn``
(:mod:`.dnn`) and ``tclfleet report`` (:mod:`.report`). The networked coordinator's command is
:mod:`coordinator.service_cli`; offline load following over the population simulator is
``tclfleet loadfollow`` (:mod:`tclfleet.sim.loadfollow_cli`)."""

from __future__ import annotations

import argparse

from . import delay, dnn, keys, report

COMMANDS = (keys, delay, dnn, report)   # the --help order


def register(sub: argparse._SubParsersAction) -> None:
    for mod in COMMANDS:
        mod.register(sub)
