"""The ``swarmguard`` command line: a thin layer over the library.

Each subsystem registers its own sub-commands here; heavy imports (torch,
pymavlink) happen inside the commands so ``swarmguard --help`` stays fast.
"""

from __future__ import annotations

import typer

from bridge import __version__

app = typer.Typer(
    name="swarmguard",
    help="Byzantine-resilient multi-UAV swarms: simulate, train, and fly over MAVLink.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"swarmguard {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Byzantine-resilient multi-UAV swarms: simulate, train, and fly over MAVLink."""


# --- sub-command registration (one line per subsystem) ---------------------
# e.g. from agents.cli import register as _register_agents; _register_agents(app)
from agents.cli import register as _register_agents; _register_agents(app)  # noqa: E402,E702
from sim.sitl.cli import register as _register_sitl; _register_sitl(app)  # noqa: E402,E702
from bridge.commands import register as _register_bridge; _register_bridge(app)  # noqa: E402,E702
from bridge.companion_cli import register as _register_companion; _register_companion(app)  # noqa: E402,E702


def main() -> None:
    app()


if __name__ == "__main__":
    main()
