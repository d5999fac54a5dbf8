"""`relloc` and `python -m relloc`: the command line (relloc.cli), with Ctrl-C at any moment, while
it loads included, ending in one line and status 130 (relloc.interrupts)."""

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
    finally:  # --help and argparse's errors end by SystemExit
        interrupts.ended()
    return status


def run() -> None:
    """The `relloc` script."""
    sys.exit(main())


if __name__ == "__main__":
    run()
