"""Progress bars on stderr for long work (tqdm): the filter's log seconds, the smoother's steps, a sweep's runs."""

from __future__ import annotations

from tqdm import tqdm


def bar(total, unit: str, desc: str, progress: bool | None, leave: bool = False, **options):
    """A tqdm bar; progress None: shown only on a terminal, True: always, False: never."""
    return tqdm(total=total, unit=unit, desc=desc, leave=leave, disable=None if progress is None else not progress,
                **options)
