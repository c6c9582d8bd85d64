"""Progress of a long command, visible wherever its output goes.

On a terminal the current stage is a live status line (a spinner that the next stage
replaces). Anywhere else (a CI log, a file, a pipe) a spinner prints nothing, so every
stage becomes one log line with the elapsed time instead. Every command uses this one
helper: ``with StageProgress(console) as progress: run(..., progress=progress)``.
"""

from __future__ import annotations

import time


class StageProgress:
    """A callable taking one stage message at a time (see the module docstring)."""

    def __init__(self, console, first: str = "starting") -> None:
        self.console = console
        self.first = first
        self.live = console.is_terminal
        self._status = None
        self._last: str | None = None
        self._start = time.perf_counter()

    def __enter__(self) -> StageProgress:
        self._start = time.perf_counter()
        if self.live:
            self._status = self.console.status(self.first)
            self._status.__enter__()
        else:
            self(self.first)
        return self

    def __exit__(self, *exc) -> None:
        if self._status is not None:
            self._status.__exit__(*exc)
            self._status = None

    def __call__(self, message: str) -> None:
        if message == self._last:
            return
        self._last = message
        if self._status is not None:
            self._status.update(message)
        else:
            elapsed = time.perf_counter() - self._start
            self.console.print(f"[{elapsed:7.1f} s] {message}", markup=False,
                               highlight=False, soft_wrap=True)

    def log(self, message: str) -> None:
        """A line that stays in the output on a terminal too (epochs, warnings)."""
        self.console.print(message, markup=False, highlight=False, soft_wrap=True)
