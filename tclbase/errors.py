"""Errors shared by every subcommand, and the check that an optional extra is installed.

The base install (``pip install .`` of a checkout, or the wheel) is what an edge device needs: the
agent, the serial bridge, ``tclfleet deploy`` and the networked coordinator. The simulator, the α
DNN, the plots and the field protocols live in extras (docs/install.md); a command that needs one
names it (:func:`require`) instead of failing on an ``ImportError``.
"""

from __future__ import annotations

import importlib.util

from tclbase import __version__

WHEEL = f"tclfleet-{__version__}-py3-none-any.whl"   # what `pip wheel --no-deps .` builds

# extra -> the top-level modules it brings itself (pyproject.toml [project.optional-dependencies]; the
# extras made only of other extras, [coordinator], [all] and [test], bring none of their own). A module
# may come with several (tqdm: the simulator's and the DNN's progress bars).
EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("scipy", "tqdm", "numba", "pvlib"),
    "dnn": ("torch", "tqdm"),
    "plots": ("matplotlib",),
    "firmware": ("platformio", "SCons"),
    "mqtt": ("paho",),
    "openadr": ("openleadr",),
    "peers": ("gridlabd",),
    "device": ("gpiozero", "w1thermsensor", "smbus2", "bme280"),
}
# module -> the first extra that brings it
MODULE_EXTRA: dict[str, str] = {}
for _extra, _modules in EXTRAS.items():
    for _m in _modules:
        MODULE_EXTRA.setdefault(_m, _extra)


def extras_for(modules: list[str] | tuple[str, ...]) -> list[str]:
    """The fewest extras that bring ``modules``, in :data:`EXTRAS` order: each step takes the extra
    that brings most of those still missing (``torch, tqdm`` → ``[dnn]``; ``scipy, tqdm, torch`` →
    ``[sim]``, ``[dnn]``). A module of no extra stands for itself."""
    left, chosen = list(dict.fromkeys(modules)), []
    while left:
        best = max(EXTRAS, key=lambda e: sum(m in EXTRAS[e] for m in left))
        if not any(m in EXTRAS[best] for m in left):
            chosen += left
            break
        chosen.append(best)
        left = [m for m in left if m not in EXTRAS[best]]
    order = list(EXTRAS)
    return sorted(chosen, key=lambda e: order.index(e) if e in order else len(order))


class UsageError(Exception):
    """Bad command-line use or bad input file: printed, exit code 2."""


class ConfigError(ValueError):
    """Invalid configuration: an agent file, a flag on top of it, or a Zenoh JSON5 file (the message
    names the field)."""


class MissingExtra(UsageError):
    """A command needs modules of an optional extra that is not installed (exit code 2)."""

    def __init__(self, command: str, modules: list[str]) -> None:
        extras = extras_for(modules)
        self.command, self.modules, self.extras = command, modules, extras
        names = ",".join(extras)
        tags = [f"[{e}]" for e in extras]
        which = tags[0] if len(tags) == 1 else ", ".join(tags[:-1]) + " and " + tags[-1]
        super().__init__(f"tclfleet {command} needs the {which} extra{'s' if len(extras) > 1 else ''} "
                         f"({', '.join(modules)} not installed): pip install '.[{names}]' in a tclfleet checkout, "
                         f"or '{WHEEL}[{names}]' (docs/install.md)")


def missing_modules(modules: tuple[str, ...] | list[str]) -> list[str]:
    """The modules of ``modules`` that cannot be imported (checked without importing them)."""
    return [m for m in modules if importlib.util.find_spec(m) is None]


def require(command: str, modules: tuple[str, ...] | list[str]) -> None:
    """Raise :class:`MissingExtra` naming the extra(s) to install if any of ``modules`` is missing."""
    gone = missing_modules(modules)
    if gone:
        raise MissingExtra(command, gone)
