"""What long work tells its user: durations in words, and a progress
report that is a bar on a terminal and a line per item when redirected."""

from __future__ import annotations

import sys
import time

PROGRESS_EVERY_S = 60.0
"""Redirected output: long work prints a line at least this often."""


def duration(seconds: float) -> str:
    """``3m05s``, ``1h02m``, ``2d03h``: two units at most."""
    seconds = max(0, int(round(seconds)))
    days, rest = divmod(seconds, 86400)
    hours, rest = divmod(rest, 3600)
    minutes, secs = divmod(rest, 60)
    if days:
        return f"{days}d{hours:02d}h"
    if hours:
        return f"{hours}h{minutes:02d}m"
    if minutes:
        return f"{minutes}m{secs:02d}s"
    return f"{secs}s"


class Progress:
    """Reports ``done`` of ``total`` items with the elapsed and remaining time.

    On a terminal one line is redrawn; redirected, each :meth:`update` prints
    a line of its own.

    Args:
        total: the number of items.
        what: the items' name ("scene", "level").
        log: where lines go (``print``); its own stream is stdout.
        stream: the stream the bar is drawn on (default stdout).
    """

    def __init__(self, total: int, what: str, log=print, stream=None):
        self.total, self.what, self.log = max(int(total), 1), what, log
        self.stream = stream or sys.stdout
        self.start = time.perf_counter()
        self.tty = getattr(self.stream, "isatty", lambda: False)() and log is print

    def line(self, done: int, note: str = "") -> str:
        """The report after ``done`` items."""
        elapsed = time.perf_counter() - self.start
        left = elapsed / done * (self.total - done) if done else None
        text = (f"{self.what} {done}/{self.total}" + (f" {note}" if note else "")
                + f"  elapsed {duration(elapsed)}")
        return text + (f"  left ~{duration(left)}" if left is not None and done < self.total
                       else "")

    def update(self, done: int, note: str = "") -> None:
        text = self.line(done, note)
        if self.tty:
            end = "\n" if done >= self.total else ""
            self.stream.write("\r" + text.ljust(78) + end)
            self.stream.flush()
        else:
            self.log(text)
