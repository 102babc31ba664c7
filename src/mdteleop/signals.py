"""Stops by signal, shared by the command line and the runtimes.

:class:`SignalExit` is the ``SystemExit`` a second SIGTERM/SIGINT/SIGHUP (or one during a
command's start-up) raises: the entry point reports it in one line and exits 128 + signal
number (``top`` and ``relay``: 0, a requested stop).
"""

from __future__ import annotations


class SignalExit(SystemExit):
    """A stop by signal ``signum``; exit status 128 + ``signum``. ``text`` says when (for the one line)."""

    def __init__(self, signum: int, text: str = "") -> None:
        super().__init__(128 + signum)
        self.signum = signum
        self.text = text
