"""The `navigator` command: one CLI, one subcommand group per pipeline stage.

Each stage owns its commands in its own module through `register(app, bench)`, so the
stages stay independent and this file only wires them together.
"""

from __future__ import annotations

import importlib
import os
import sys

import typer

from navigator.errors import NavigatorError

# (module, which registers its commands on the root app and on `bench`)
STAGE_CLIS = (
    "navigator.anatomy.cli",
    "navigator.geometry.cli",
    "navigator.planning.cli",
    "navigator.imaging.cli",
    "navigator.robot.cli",
    "navigator.analysis.cli",
    "navigator.twin.cli",
    "navigator.loop_cli",
)


def build_app() -> typer.Typer:
    """Root app with every stage's commands and the `bench` group."""
    app = typer.Typer(
        name="navigator",
        help="Contact-aware navigation of guidewires and catheters through the aortic arch.",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )
    bench = typer.Typer(help="Benchmarks: each prints its numbers next to a comparison.",
                        no_args_is_help=True)
    for name in STAGE_CLIS:
        importlib.import_module(name).register(app, bench)
    app.add_typer(bench, name="bench")
    return app


def main(argv: list[str] | None = None) -> None:
    """Entry point: user-facing errors become one clear line and exit code 2."""
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    app = build_app()
    try:
        code = app(args=argv, standalone_mode=False)
    except NavigatorError as err:
        typer.secho(f"error: {err}", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except typer.Abort:
        typer.secho("aborted", err=True)
        sys.exit(130)
    except SystemExit:
        raise
    except Exception as err:  # click usage errors (click is typer's, bundled since 0.2x)
        if callable(getattr(err, "show", None)) and isinstance(getattr(err, "exit_code", None), int):
            err.show()
            sys.exit(err.exit_code)
        raise
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
