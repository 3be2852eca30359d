"""Rich progress bars on stderr for long loops (training epochs, mapping)."""

from __future__ import annotations

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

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
    """Factory for engine.train.Trainer(progress=...)."""
    return LossBar(total, description)
