"""Progress of long stages, with rate and ETA: a bar on a terminal, lines in the log elsewhere.

On a terminal, :class:`Progress` draws a ``tqdm`` bar on stderr. Elsewhere (a
log file, CI, a pipe) it logs a line such as
``detect take01: 250/1000 frames [00:03<00:09, 81.2 frames/s]`` at most every
:data:`LOG_EVERY_S` seconds and once at the end, on the ``mocap.progress``
logger at INFO level (the command line shows it unless ``--quiet``).

>>> with Progress("detect", total=3, enabled=False) as bar:
...     for k in range(3):
...         bar.update(k + 1)
>>> bar.count
3
"""

from __future__ import annotations

import logging
import sys
import time

__all__ = ["LOG_EVERY_S", "Progress"]

log = logging.getLogger("mocap.progress")

LOG_EVERY_S = 10.0
"""Seconds between two progress lines in the log (not on a terminal)."""


def _on_terminal() -> bool:
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


class Progress:
    """Progress of one stage: ``update`` with the count done, ``close`` at the end.

    Parameters
    ----------
    label : str
        What is being done (``"detect take01"``).
    total : int or None
        How many items in all (None: unknown, no ETA).
    enabled : bool or None
        True: always report; False: never; None: a bar on a terminal, log
        lines otherwise.
    unit : str
        The items' name, plural (``"frames"``, ``"iterations"``).
    """

    def __init__(self, label: str, total: int | None = None, enabled: bool | None = None,
                 unit: str = "frames") -> None:
        self.label, self.total, self.unit = label, total, unit
        self.count = 0
        self.enabled = enabled is not False
        self._bar = None
        self._t0 = self._last_log = time.monotonic()
        if self.enabled and _on_terminal():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=label, unit=unit.rstrip("s") or unit, file=sys.stderr,
                             dynamic_ncols=True, leave=True, mininterval=0.1)

    # ------------------------------------------------------------------ reporting
    def text(self) -> str:
        """The current state as one line: count, total, elapsed, ETA, rate."""
        from tqdm import tqdm

        elapsed = time.monotonic() - self._t0
        line = tqdm.format_meter(self.count, self.total, elapsed, prefix=self.label,
                                 unit=self.unit.rstrip("s") or self.unit, ncols=0)
        return line.replace(f"{self.unit.rstrip('s')}/s", f"{self.unit}/s")

    def update(self, count: int | None = None) -> None:
        """Set the count done (or count one more with no argument)."""
        new = self.count + 1 if count is None else int(count)
        if self._bar is not None:
            self._bar.update(new - self.count)
        self.count = new
        if self.enabled and self._bar is None:
            now = time.monotonic()
            if now - self._last_log >= LOG_EVERY_S:
                self._last_log = now
                log.info("%s", self.text())

    def close(self) -> None:
        """End the bar (or log the final line)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled:
            log.info("%s", self.text())
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
