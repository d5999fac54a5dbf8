"""Progress bars on stderr for long work (tqdm): the filter's log seconds, the smoother's steps, a sweep's runs."""

from __future__ import annotations

import sys

from tqdm import tqdm

LINE_SECONDS = 30.0  # off a terminal, a progress line this often (a job's log; a review's: a fleet's
# four and a half minutes said nothing between its first line and its noise estimate's)
LINE_FORMAT = "{{desc}}: {{n_fmt}} of {{total_fmt}} {units} ({{percentage:.0f}} %), {{elapsed}} in, about {{remaining}} left"


def bar(total, unit: str, desc: str, progress: bool | None, leave: bool = False, **options):
    """A tqdm bar; progress None: shown only on a terminal, True: always, False: never. With progress
    None off a terminal (a job's log file), a plain line every LINE_SECONDS instead, none for shorter work."""
    lines = LINE_SECONDS
    if progress is None and not _terminal():
        return _LineBar(total=total, unit=unit, desc=desc, file=_Lines(), mininterval=lines, maxinterval=lines, delay=lines,
                    bar_format=LINE_FORMAT.format(units=unit if unit.endswith("s") else unit + "s"), **options)
    return tqdm(total=total, unit=unit, desc=desc, leave=leave, disable=None if progress is None else not progress,
                **options)


def _terminal() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed
        return False


class _LineBar(tqdm):
    """A bar whose postfix (the smoother's hypothesis, the noise estimate's sigma) does not force a
    line out: only time does, every LINE_SECONDS (they wrote a line a step, at 00:00)."""

    def set_postfix(self, ordered_dict=None, refresh=True, **kwargs):
        super().set_postfix(ordered_dict, refresh=False, **kwargs)

    def set_postfix_str(self, s="", refresh=True):
        super().set_postfix_str(s, refresh=False)


class _Lines:
    """A file for tqdm that writes each refresh as a line of its own on stderr, once."""

    def __init__(self):
        self.last = ""

    def write(self, text: str):
        text = text.replace("\r", "").strip()
        if text and text != self.last:
            self.last = text
            sys.stderr.write(text + "\n")

    def flush(self):
        sys.stderr.flush()
