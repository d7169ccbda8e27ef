"""Helpers for tests that start the project's commands as child processes."""

from __future__ import annotations

import signal


def default_sigint() -> None:
    """``preexec_fn`` that gives the child SIGINT's default action before it starts.

    A shell without job control starts background commands with SIGINT ignored (POSIX), and
    children inherit that; Python then installs no KeyboardInterrupt handler, so a test that
    sends SIGINT would time out when the suite was started with ``&`` (``nohup make test &``),
    whatever the command under test does.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
