"""The ``rooflander`` command line.

Simulator commands import ``sim`` inside the command, so ``rooflander fly`` never loads it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from app.config import Settings, SettingsError, load_settings
from app.logs import configure_logging

cli = typer.Typer(
    name="rooflander",
    help="Land a PX4 multirotor on a pad on the roof of a moving car.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_cli = typer.Typer(help="Benchmarks: our code against a named anchor, one JSON line.")
cli.add_typer(bench_cli, name="bench")

SettingsOpt = Annotated[
    str | None,
    typer.Option("--settings", "-s", help="Profile name in settings/ or a path to a TOML file."),
]


def _settings(profile: str | Path | None) -> Settings:
    """Load settings or exit with the refusal message (exit code 2)."""
    try:
        settings = load_settings(profile)
    except SettingsError as exc:
        typer.echo(f"rooflander: {exc}", err=True)
        raise typer.Exit(2) from None
    configure_logging(settings.log.level, settings.log.json_logs)
    return settings


@cli.command("settings")
def settings_cmd(
    profile: SettingsOpt = None,
    reference: Annotated[
        bool, typer.Option("--reference", help="Print the Markdown reference of every setting.")
    ] = False,
) -> None:
    """Validate and print the effective settings as JSON (or the settings reference)."""
    if reference:
        from app.settings_doc import settings_reference

        typer.echo(settings_reference(), nl=False)
        return
    settings = _settings(profile)
    typer.echo(json.dumps(settings.model_dump(mode="json"), indent=2))


def main() -> None:
    """Console-script entry point."""
    cli()


if __name__ == "__main__":
    main()
