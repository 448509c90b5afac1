"""Errors shared by every subcommand."""


class UsageError(Exception):
    """Bad command-line use or bad input file: printed, exit code 2."""
