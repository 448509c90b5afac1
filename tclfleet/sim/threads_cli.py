"""``--threads N`` of ``tclfleet simulate`` and ``tclfleet regulate``: the threads the compiled
simulator kernels run a tick on (:func:`tclfleet.sim.kernels.threads_setting` holds the rule)."""

from __future__ import annotations

import argparse

from tclbase.cliutil import usage_on


def threads_arg(p: argparse.ArgumentParser) -> None:
    """``--threads N``: the simulator's compiled kernels run a tick on N threads (the rule and the
    default, every core, are :func:`tclfleet.sim.kernels.threads_setting`'s)."""
    p.add_argument("--threads", type=_threads, metavar="N",
                   help="threads the compiled simulator kernels run each tick on (default: $TCLFLEET_THREADS, else "
                        "every core; the results are the same bits whatever N)")


def _threads(value: str) -> int:
    from . import kernels

    try:
        return kernels.threads_setting(value, "")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def use_threads(args: argparse.Namespace) -> None:
    """Apply ``--threads`` (and check ``TCLFLEET_THREADS``, read when the kernels module loads: exit 2)."""
    with usage_on(ValueError):
        from . import kernels
    if getattr(args, "threads", None) is not None:
        kernels.set_threads(args.threads)
