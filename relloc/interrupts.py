"""Ctrl-C at any moment of a command ends it with "relloc: interrupted" and status 130 (after a
sweep's line of what it kept), never a traceback.

Left to itself Python prints a traceback in three places: an interrupt inside a library's import
(inside `import gtsam` it surfaces as "ImportError: initialization failed"), one inside a
finaliser (llvmlite's: "Exception ignored in ..."; Python drops it and the command carries on),
and a second interrupt while the first is being handled or the interpreter shuts down; and one
that passed through exec()'d code ends the process by SIGINT at exit (see `ended`).
"""

from __future__ import annotations

import _thread
import contextlib
import signal
import sys
import threading

_running = [False]  # a command installed these and has not ended
_received = [False]  # Ctrl-C has come since install()
_in_hook = [False]  # the unraisable hook is sending an interrupt on


@contextlib.contextmanager
def held():
    """Ctrl-C waits until the block ends (a library's import, moving outputs in), then interrupts as
    usual: SIGINT blocked in this thread, restored as it was (so blocks nest)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _interrupt(signum, frame):
    if _in_hook[0]:  # not inside the hook that sends it on: once it has returned
        _later()
        return
    _received[0] = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # one interrupt is enough: the ones after it are ignored
    raise KeyboardInterrupt


def received() -> bool:
    """Whether Ctrl-C has come to this command: a library may turn the KeyboardInterrupt into an
    error of its own (numba, interrupted while it compiles, later raises "RuntimeError: no compiled
    object yet"), which is then the interrupt's, not a failure of the command's."""
    return _received[0]


def stopped() -> int:
    """A command's end on Ctrl-C: "relloc: interrupted", and the status a shell gives a SIGINT."""
    print("relloc: interrupted", file=sys.stderr)
    return 130


def _later() -> None:
    """An interrupt of the main thread in 10 ms, from another thread: outside the hook that asks."""
    timer = threading.Timer(0.01, _thread.interrupt_main)
    timer.daemon = True
    timer.start()


def _unraisable(hook):
    def handle(unraisable):
        if not issubclass(unraisable.exc_type, KeyboardInterrupt):
            if not _received[0]:  # after Ctrl-C, a finaliser of a library cut off mid-way (llvmlite's) may fail
                hook(unraisable)
        elif _running[0]:  # the interrupt a finaliser swallowed, sent again to the command
            _in_hook[0] = True
            try:
                signal.signal(signal.SIGINT, _interrupt)
                _later()
            finally:
                _in_hook[0] = False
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
    # An interrupt that passed through code run by exec() of a string (numba's generated code,
    # dataclasses) leaves CPython 3.11 flagged to end the process by SIGINT at exit, status -2 and
    # no word, though the command caught it; exec() of a string clears that flag on entry.
    exec("pass")
