"""A key file given on the command line (``--command-key``, ``--operator-key``): loaded, or one line naming
the flag (exit 2). Beside :mod:`tclbase.cliutil` rather than in it: it needs the agent's key code
(:mod:`edge_agent.fleetkeys`), which the CLI base layer must not import."""

from __future__ import annotations

from tclbase.errors import UsageError


def load_key_flag(flag: str, path: str):
    """The key file ``path`` given to ``flag`` (:func:`edge_agent.fleetkeys.load_key`); an unreadable,
    malformed or over-permissive file is a :class:`UsageError` naming the flag (exit 2)."""
    from edge_agent.fleetkeys import KeyFileError, load_key  # here: building the parser imports no agent code

    try:
        return load_key(path)
    except (KeyFileError, OSError) as e:
        raise UsageError(f"{flag} {path}: {e}") from None
