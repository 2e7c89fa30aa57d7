"""Progress display for long work (BVH builds, benchmark stages), on the terminal."""

from __future__ import annotations

from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn


class BenchProgress:
    """A rich progress line per stage; builds report triangles placed in leaves. Off a
    terminal (logs, CI) each stage is one plain line, printed when it starts."""

    def __init__(self, console):
        self._plain = not console.is_terminal
        self._console = console
        self._progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                  TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
                                  console=console, transient=False)
        self._task = None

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

    def stage(self, text, total=None):
        if self._plain:
            self._console.print(text, highlight=False)
            return
        self._finish()
        self._task = self._progress.add_task(text, total=total)

    def build(self, done, total):
        if self._task is not None and not self._plain:
            self._progress.update(self._task, completed=done, total=max(total, 1))
