"""Commands of this stage (filled in by the stage's owner)."""

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this stage's commands to the root app and the bench group."""
