"""Progress bars with ETA for the CLI's long jobs (sweep, predict eval/train, soak, fit).

On a terminal: a ``rich`` bar on stderr (done/total, elapsed, ETA). Elsewhere (CI logs, a
pipe): one plain line on stderr at most every ``every_s`` seconds and at the end, so logs show
progress without carriage-return noise. ETA = elapsed / done * (total - done), the plain
linear extrapolation; shown once the first unit is done.

Use::

    with Bar(total, "experiments") as bar:
        bar.advance(n)          # n more units done
        bar.describe("fitting") # optional: what is being done right now
"""

from __future__ import annotations

import sys
import time


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    if s < 60:
        return f"{s:.0f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


class Bar:
    """A progress bar over ``total`` units of ``unit``; a no-op when ``enabled`` is false."""

    def __init__(self, total: int, unit: str = "", *, enabled: bool = True, stream=None,
                 every_s: float = 10.0, label: str = "") -> None:
        self.total = max(int(total), 1)
        self.unit = unit
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.label = label
        self.done = 0
        self.t0 = time.monotonic()
        self._last_line = -1e9
        self._rich = None
        self._task = None

    # -- context ---------------------------------------------------------------------------
    def __enter__(self) -> Bar:
        self.t0 = time.monotonic()
        if self.enabled and getattr(self.stream, "isatty", lambda: False)():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._rich = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn(self.unit), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                console=Console(file=self.stream), transient=False,
            )
            self._rich.start()
            self._task = self._rich.add_task(self.label, total=self.total)
        return self

    def __exit__(self, *exc) -> None:
        if self._rich is not None:
            self._rich.stop()
        elif self.enabled and exc[0] is None:
            self._line(final=True)

    # -- updates ---------------------------------------------------------------------------
    def eta_s(self) -> float | None:
        if self.done <= 0:
            return None
        el = time.monotonic() - self.t0
        return el / self.done * max(self.total - self.done, 0)

    def describe(self, label: str) -> None:
        self.label = label
        if self._rich is not None:
            self._rich.update(self._task, description=label)

    def advance(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        if not self.enabled:
            return
        if self._rich is not None:
            self._rich.update(self._task, completed=self.done)
        elif time.monotonic() - self._last_line >= self.every_s:
            self._line()

    def _line(self, final: bool = False) -> None:
        self._last_line = time.monotonic()
        el = time.monotonic() - self.t0
        eta = self.eta_s()
        tail = "done" if final else ("eta ?" if eta is None else f"eta {_fmt_s(eta)}")
        lab = f"{self.label}: " if self.label else ""
        print(f"  {lab}{self.done}/{self.total} {self.unit}, {_fmt_s(el)} elapsed, {tail}",
              file=self.stream, flush=True)
