"""Ctrl-C at any moment of a command ends it with one line and status 130.

Two places would otherwise print a traceback: an interrupt inside a library's import (inside
`import gtsam` it surfaces as "ImportError: initialization failed") and one inside a finaliser
(llvmlite's: "Exception ignored in ..."), where Python drops it and the command carries on.
"""

from __future__ import annotations

import contextlib
import signal
import sys


@contextlib.contextmanager
def held():
    """Ctrl-C waits until the block ends (a library's import), then interrupts as usual."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _unraisable(hook):
    def handle(unraisable):
        if issubclass(unraisable.exc_type, KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)  # the interrupt a finaliser swallowed, sent again to the command
        else:
            hook(unraisable)
    return handle


def forward_from_finalisers() -> None:
    """An interrupt that a finaliser swallowed reaches the command instead of printing a traceback."""
    if not getattr(sys.unraisablehook, "relloc", False):
        sys.unraisablehook = _unraisable(sys.unraisablehook)
        sys.unraisablehook.relloc = True
