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


def _plain_type_labels() -> None:
    """typer 0.2x labels every option with its Python type (``<int>``, ``<str>``, ``<bool>``), noise beside the help
    text: show click's labels instead (INTEGER, FLOAT, TEXT, PATH) and nothing for an on/off flag. Help rendering only;
    a typer without the hook keeps its own labels."""
    try:
        from typer.core import TyperArgument, TyperOption
    except ImportError:  # pragma: no cover
        return
    for cls in (TyperOption, TyperArgument):
        _plain_labels(cls)


def _plain_labels(cls: type) -> None:
    orig = getattr(cls, "display_type_rich", None)
    if orig is None or getattr(orig, "_swarmguard", False):
        return
    names = {"int": "INTEGER", "float": "FLOAT", "str": "TEXT", "bool": "", "Path": "PATH", "path": "PATH"}

    def display_type_rich(self, ctx):  # type: ignore[no-untyped-def]
        if self.metavar is not None:
            return self.metavar
        if getattr(self, "is_flag", False):
            return ""
        label = orig(self, ctx)
        if not isinstance(label, str) or not label.startswith("<"):
            return label
        many = label.endswith("...")
        core = label.rstrip(".")[1:-1]
        if core.startswith("list[") and core.endswith("]"):
            core, many = core[5:-1], True
        out = names.get(core, core.upper())
        return out + ("..." if many and out else "")

    display_type_rich._swarmguard = True  # type: ignore[attr-defined]
    cls.display_type_rich = display_type_rich  # type: ignore[attr-defined]


_plain_type_labels()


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
