"""`relloc` and `python -m relloc`: the command line (relloc.cli), with Ctrl-C while it loads
ending in one line and status 130 like Ctrl-C anywhere else, and ignored once the command has
ended (Python's shutdown restores the default action, which would kill it without a word)."""

import signal
import sys

from relloc.interrupts import held


def main(argv=None) -> int:
    try:
        with held():
            from relloc import cli  # deferred: numpy loads here, with Ctrl-C held until it has
        status = cli.main(argv)
    except KeyboardInterrupt:
        status = 130
        print("relloc: interrupted", file=sys.stderr)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the command has ended: its status stands
    return status


if __name__ == "__main__":
    sys.exit(main())
