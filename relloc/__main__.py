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
        status = 130
        print("relloc: interrupted", file=sys.stderr)
    interrupts.ended()
    return status


def run() -> None:
    """The `relloc` script: an interrupted command exits at once, without the interpreter's shutdown
    (where a library's teardown can meet the interrupt again and end the process by SIGINT)."""
    status = main()
    if status == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    run()
