"""Rich progress bars on stderr for long loops (training epochs, mapping, eval, synth)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from geograph_cli.cli.console import stderr


class LossBar:
    """One epoch's bar: steps done, ETA and the running mean of each loss."""

    def __init__(self, total: int, description: str) -> None:
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[losses]}"),
            console=stderr, transient=False,
        )
        self.task = self.progress.add_task(description, total=total, losses="")
        self.progress.start()

    def update(self, losses: dict[str, float]) -> None:
        text = " ".join(f"{k}={v:.3f}" for k, v in losses.items())
        self.progress.update(self.task, advance=1, losses=text)

    def close(self) -> None:
        self.progress.stop()


def loss_bar(total: int, description: str) -> LossBar:
    """Factory for training.loop.Trainer(progress=...)."""
    return LossBar(total, description)


class _RateColumn(ProgressColumn):
    """Images per second of a task."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("-- img/s" if speed is None else f"{speed:.2f} img/s")


class ImageBar:
    """Images done, images/s and ETA on stderr (off when stderr is not a terminal)."""

    def __init__(self, total: int, description: str) -> None:
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            _RateColumn(), TimeElapsedColumn(), TimeRemainingColumn(), console=stderr,
            disable=not stderr.is_terminal)
        self.task = self.progress.add_task(description, total=total)
        self.progress.start()

    def advance(self, count: int) -> None:
        self.progress.update(self.task, advance=count)

    def close(self) -> None:
        self.progress.stop()


@contextmanager
def count_bar(label: str, total: int | None = None, eta: bool = False
              ) -> Iterator[Callable[[int, int], None]]:
    """A transient bar (off when stderr is not a terminal) for the block; yields
    update(done, total), the callback the library's progress arguments take."""
    columns: list[ProgressColumn] = [TextColumn(label), BarColumn(), MofNCompleteColumn()]
    if eta:
        columns.append(TimeRemainingColumn())
    with Progress(*columns, console=stderr, transient=True,
                  disable=not stderr.is_terminal) as bar:
        task = bar.add_task(label, total=total)
        yield lambda done, total_: bar.update(task, completed=done, total=total_)
