"""Errors shared by every subcommand, and the check that an optional extra is installed.

The base install (``pip install tclfleet``) is what an edge device needs: the agent, the serial
bridge and ``tclfleet deploy``. The coordinator host's offline tools and the plots live in extras;
a command that needs one names it (:func:`require`) instead of failing on an ``ImportError``.
"""

from __future__ import annotations

import importlib.util

# extra -> the top-level modules it provides (pyproject.toml [project.optional-dependencies])
EXTRAS: dict[str, tuple[str, ...]] = {
    "coordinator": ("torch", "scipy", "tqdm", "numba"),
    "plots": ("matplotlib",),
    "firmware": ("platformio", "SCons"),
    "mqtt": ("paho",),
    "openadr": ("openleadr",),
    "peers": ("gridlabd",),
}
MODULE_EXTRA: dict[str, str] = {m: extra for extra, mods in EXTRAS.items() for m in mods}


class UsageError(Exception):
    """Bad command-line use or bad input file: printed, exit code 2."""


class ConfigError(ValueError):
    """Invalid configuration: an agent file, a flag on top of it, or a Zenoh JSON5 file (the message
    names the field)."""


class MissingExtra(UsageError):
    """A command needs modules of an optional extra that is not installed (exit code 2)."""

    def __init__(self, command: str, modules: list[str]) -> None:
        extras = sorted({MODULE_EXTRA.get(m, m) for m in modules}, key=lambda e: list(EXTRAS).index(e) if e in EXTRAS else len(EXTRAS))
        self.command, self.modules, self.extras = command, modules, extras
        names = ",".join(extras)
        which = " and ".join(f"[{e}]" for e in extras)
        super().__init__(f"tclfleet {command} needs the {which} extra{'s' if len(extras) > 1 else ''} "
                         f"({', '.join(modules)} not installed): pip install '.[{names}]' in a tclfleet checkout "
                         f"(or the wheel with that extra)")


def missing_modules(modules: tuple[str, ...] | list[str]) -> list[str]:
    """The modules of ``modules`` that cannot be imported (checked without importing them)."""
    return [m for m in modules if importlib.util.find_spec(m) is None]


def require(command: str, modules: tuple[str, ...] | list[str]) -> None:
    """Raise :class:`MissingExtra` naming the extra(s) to install if any of ``modules`` is missing."""
    gone = missing_modules(modules)
    if gone:
        raise MissingExtra(command, gone)
