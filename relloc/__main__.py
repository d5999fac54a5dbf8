"""`relloc` and `python -m relloc`: the command line (relloc.cli), with Ctrl-C at any moment, while
it loads included, ending in one line and status 130 (relloc.interrupts)."""

import os
import sys

from relloc import interrupts


def main(argv=None) -> int:
    interrupts.install()
    try:
        with interrupts.held():
            from relloc import cli  # deferred: numpy loads here, with Ctrl-C held until it has
        status = cli.main(argv)
    except KeyboardInterrupt:
        status = interrupts.stopped()
    finally:  # --help and argparse's errors end by SystemExit
        interrupts.ended()
    return status


def run() -> None:
    """The `relloc` script. After Ctrl-C the process ends without the interpreter's teardown: a
    library cut off mid-way (llvmlite, inside numba's first compilation) can crash as its objects
    are collected ("free(): double free detected", SIGABRT; CI has also seen SIGSEGV), after the
    command's one line."""
    status = main()
    if interrupts.received():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    run()
