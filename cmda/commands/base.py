"""What every subcommand shares: the user-facing error, exit codes and common flags."""

from __future__ import annotations


class CliError(Exception):
    """An error for the user: printed as one line, exit code 2."""
