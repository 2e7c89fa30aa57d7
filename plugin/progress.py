"""Progress display for long work (BVH builds, benchmark stages), on the terminal."""

from __future__ import annotations

import time

from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class BenchProgress:
    """A rich progress line per stage; builds report triangles placed in leaves. Off a
    terminal (logs, CI) each stage is one plain line, printed when it starts.

    With a plan (``plan(total)``: the whole job's work in any unit, ``advance(n)`` as parts
    finish) every stage line starts with the share done and the expected time left, from
    the rate so far."""

    def __init__(self, console):
        self._plain = not console.is_terminal
        self._console = console
        self._progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                  TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
                                  console=console, transient=False)
        self._task = None
        self._total = self._done = 0.0
        self._start = None

    def __enter__(self):
        if not self._plain:
            self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        if self._plain:
            return False
        self._finish()
        return self._progress.__exit__(*exc)

    def _finish(self):
        if self._task is not None:
            task = self._progress.tasks[-1]
            self._progress.update(self._task, completed=task.total or 1, total=task.total or 1)

    def plan(self, total: float):
        self._total, self._done, self._start = float(total), 0.0, time.perf_counter()

    def advance(self, n: float = 1):
        self._done += n

    def eta(self) -> str:
        """'[k% done, about T left] ' once some of a planned job is done, else ''."""
        if not self._total:
            return ""
        share = min(self._done / self._total, 1.0)
        if share <= 0:
            return "[0%] "
        left = (time.perf_counter() - self._start) * (1 - share) / share
        return f"[{100 * share:.0f}%, about {_duration(left)} left] "

    def stage(self, text, total=None):
        text = self.eta() + text
        if self._plain:
            self._console.print(text, highlight=False)
            return
        self._finish()
        self._task = self._progress.add_task(text, total=total)

    def build(self, done, total):
        if self._task is not None and not self._plain:
            self._progress.update(self._task, completed=done, total=max(total, 1))
