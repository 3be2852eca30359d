"""Progress on stderr for every long job: one module, one behaviour.

``Stages`` shows the stages of a command (map: read, detect, associate, merge, refine,
write; prepare: read, copy, index; ...). On a terminal the running stage has a live line (a
bar when its size is known, counts, rate and elapsed time); when it ends, a line with its
summary takes its place. When stderr is not a terminal (a log file, CI, tests) nothing
moves: each stage prints one line when it ends, ``stage: summary (1.2 s)``. Under -q
nothing is shown. ``count_bar`` (a stage as a context manager with update(done, total),
the callback the library's progress arguments take) and ``loss_bar`` (training epochs
and validation) are built on it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from geograph_cli.cli import console as out


class _RateColumn(ProgressColumn):
    """Items per second of a task (the task's 'unit' field names them)."""

    def render(self, task: Task) -> Text:
        unit = task.fields.get("unit", "")
        if not unit or task.total is None:
            return Text("")
        speed = task.finished_speed or task.speed
        return Text(f"-- {unit}/s" if speed is None else f"{speed:.2f} {unit}/s")


class Stages:
    """The stages of one command on stderr (see the module notes).

    start(name, total, unit) opens a stage (total None: size unknown); advance(count) /
    update(done, total) move it; finish(summary) closes it with its one-line summary;
    close() ends the display (a stage still open is closed without a summary). begin /
    end are start / finish under the names the library's progress protocols use.
    """

    def __init__(self, console: Console | None = None, eta: bool = False,
                 extra: ProgressColumn | None = None) -> None:
        self.console = console or out.stderr
        self.live = self.console.is_terminal and not out.quiet()
        self.progress: Progress | None = None
        self.columns: list[ProgressColumn] = [
            SpinnerColumn(), TextColumn("[bold]{task.description}"),
            BarColumn(), MofNCompleteColumn(), _RateColumn(), TimeElapsedColumn()]
        if eta:
            self.columns.append(TimeRemainingColumn())
        if extra is not None:
            self.columns.append(extra)
        self.task: TaskID | None = None
        self.name = ""
        self.started = 0.0
        self.done = 0
        self.total: int | None = None

    def start(self, name: str, total: int | None = None, unit: str = "",
              done: int = 0) -> None:
        """Open stage name of total items (done of them already, e.g. on resume)."""
        if self.task is not None:
            self.finish()
        self.name, self.total, self.done = name, total, done
        self.started = time.perf_counter()
        if self.live:
            if self.progress is None:
                self.progress = Progress(*self.columns, console=self.console)
                self.progress.start()
            self.task = self.progress.add_task(name, total=total, completed=done, unit=unit,
                                               losses="")
        else:
            self.task = TaskID(-1)

    def advance(self, count: int = 1, **fields: Any) -> None:
        """count more items of the open stage done."""
        self.done += count
        if self.progress is not None and self.task is not None and self.task >= 0:
            self.progress.update(self.task, advance=count, **fields)

    def update(self, done: int, total: int | None = None) -> None:
        """done of total items of the open stage (total None: unchanged)."""
        self.done = done
        if total is not None:
            self.total = total
        if self.progress is not None and self.task is not None and self.task >= 0:
            self.progress.update(self.task, completed=done, total=self.total)

    def finish(self, summary: str = "") -> None:
        """Close the open stage: its line shows the summary (and the time it took)."""
        if self.task is None:
            return
        seconds = time.perf_counter() - self.started
        text = f"{self.name}: {summary}" if summary else self.name
        if self.progress is not None and self.task >= 0:
            # The finished stage leaves the live area as a plain line above it.
            self.progress.remove_task(self.task)
            self.progress.console.print(f"[green]✓[/green] {text} ({seconds:.1f} s)",
                                        highlight=False)
        else:
            out.info(f"{text} ({seconds:.1f} s)")
        self.task = None

    def close(self) -> None:
        """End the display; an open stage is closed without a summary line."""
        if self.task is not None and self.progress is not None and self.task >= 0:
            self.progress.remove_task(self.task)
        self.task = None
        if self.progress is not None:
            self.progress.stop()
            self.progress = None

    # The library's progress protocol (data.prepare.PrepareProgress, MapProgress).
    def begin(self, stage: str, total: int | None = None) -> None:
        """start(stage, total)."""
        self.start(stage, total)

    def end(self, stage: str, summary: str) -> None:
        """finish(summary) of the open stage."""
        self.finish(summary)

    @contextmanager
    def stage(self, name: str, total: int | None = None, unit: str = ""
              ) -> Iterator[Stages]:
        """start(...) for the block, finish() after it (close() if it raises)."""
        self.start(name, total, unit)
        try:
            yield self
        except BaseException:
            self.close()
            raise
        self.finish()


@contextmanager
def count_bar(label: str, total: int | None = None, eta: bool = False
              ) -> Iterator[Callable[[int, int], None]]:
    """One stage for the block; yields update(done, total), the callback the library's
    progress arguments take. Not on a terminal: one line when the block ends."""
    stages = Stages(eta=eta)
    stages.start(label, total)
    try:
        yield stages.update
        stages.finish(f"{stages.done}" + (f" of {stages.total}" if stages.total else ""))
    finally:
        stages.close()


class _LossColumn(ProgressColumn):
    def render(self, task: Task) -> Text:
        return Text(task.fields.get("losses", ""))


class LossBar:
    """One epoch (or one validation): steps done, ETA and the running mean of each loss.

    Not on a terminal: one line when it closes, with the last losses or the metrics given
    to close()."""

    def __init__(self, total: int, description: str) -> None:
        self.stages = Stages(eta=True, extra=_LossColumn())
        self.stages.start(description, total, unit="step")
        self.text = ""

    def update(self, losses: dict[str, float]) -> None:
        self.text = " ".join(f"{k}={v:.3f}" for k, v in losses.items())
        self.stages.advance(1, losses=self.text)

    def close(self, metrics: dict[str, float] | None = None) -> None:
        if metrics:
            self.text = " ".join(f"{k}={v:.3f}" for k, v in metrics.items())
        steps = f"{self.stages.done} of {self.stages.total} step(s)"
        self.stages.finish(f"{steps}, {self.text}" if self.text else steps)
        self.stages.close()


def loss_bar(total: int, description: str) -> LossBar:
    """Factory for training.loop.Trainer(progress=...)."""
    return LossBar(total, description)
