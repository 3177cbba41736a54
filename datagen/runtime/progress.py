"""The one progress bar: rich on stderr, or nothing at all when disabled (tests, --quiet)."""
from __future__ import annotations


class Bar:
    """`with Bar("render", total, unit="views") as bar: bar.advance(n)`; extra text fields via update()."""

    def __init__(self, label: str, total: int, *, enabled: bool = True, unit: str = "", completed: int = 0,
                 fields: tuple[str, ...] = (), transient: bool = False):
        self._bar = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                   TimeRemainingColumn)
        cols = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn()]
        if unit:
            cols.append(TextColumn(unit))
        cols += [TextColumn(f"{f} {{task.fields[{f}]}}") for f in fields]
        cols += [TimeElapsedColumn(), TimeRemainingColumn()]
        self._bar = Progress(*cols, console=Console(stderr=True), transient=transient)
        self._task = self._bar.add_task(label, total=total, completed=completed, **{f: "-" for f in fields})

    def __enter__(self) -> "Bar":
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.stop()
        return False

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(self._task, advance=n)

    def update(self, completed: int | None = None, **fields) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=completed, **fields)
