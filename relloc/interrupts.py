"""Ctrl-C at any moment of a command ends it with one line and status 130.

Left to itself Python prints a traceback in three places: an interrupt inside a library's import
(inside `import gtsam` it surfaces as "ImportError: initialization failed"), one inside a
finaliser (llvmlite's: "Exception ignored in ..."; Python drops it and the command carries on),
and a second interrupt while the first is being handled or the interpreter shuts down.
"""

from __future__ import annotations

import contextlib
import signal
import sys

_running = [False]  # a command installed these and has not ended


@contextlib.contextmanager
def held():
    """Ctrl-C waits until the block ends (a library's import), then interrupts as usual."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _interrupt(signum, frame):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # one interrupt is enough: the ones after it are ignored
    raise KeyboardInterrupt


def _unraisable(hook):
    def handle(unraisable):
        if not issubclass(unraisable.exc_type, KeyboardInterrupt):
            hook(unraisable)
        elif _running[0]:  # the interrupt a finaliser swallowed, sent again to the command
            signal.signal(signal.SIGINT, _interrupt)
            signal.raise_signal(signal.SIGINT)
    return handle


def install() -> None:
    """For a command's process (not for library use): the first Ctrl-C interrupts, later ones are
    ignored, and one that a finaliser swallowed reaches the command."""
    _running[0] = True
    signal.signal(signal.SIGINT, _interrupt)
    sys.unraisablehook = _unraisable(sys.unraisablehook)


def ended() -> None:
    """The command has ended: its status stands, whatever Ctrl-C comes during the shutdown."""
    _running[0] = False
    signal.signal(signal.SIGINT, signal.SIG_IGN)
