"""The graphcal command line: parse, call the library, render. Errors become one red line, exit 1."""

from __future__ import annotations

import sys
from typing import Optional

import typer
from rich.console import Console

from graphcal import __version__
from graphcal.errors import GraphcalError

app = typer.Typer(
    name="graphcal",
    help="Factor-graph boresight calibration and strip adjustment for mobile laser scanning.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err_console = Console(stderr=True)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"graphcal {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """graphcal: boresight and trajectory from plane patches, with no test field."""


@app.command("config")
def config_cmd() -> None:
    """Print every setting with its default and description."""
    from rich.table import Table

    from graphcal.config import describe_defaults

    table = Table(title="graphcal settings (project file keys)", show_lines=False)
    table.add_column("key", style="cyan", no_wrap=True)
    table.add_column("default")
    table.add_column("description")
    for key, default, description in describe_defaults():
        table.add_row(key, default, description)
    Console(width=160).print(table)


def main() -> None:
    """Entry point: library errors are one red line and exit code 1, never a traceback."""
    try:
        app()
    except GraphcalError as exc:
        err_console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except KeyboardInterrupt:
        err_console.print("[red]interrupted:[/red] no partial output was left behind")
        sys.exit(130)


if __name__ == "__main__":
    main()
