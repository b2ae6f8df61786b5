import subprocess
import sys

from typer.testing import CliRunner

from bridge import __version__
from bridge.cli import app


def test_version_flag():
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"swarmguard {__version__}"


def test_help_lists_program():
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "swarmguard" in result.stdout.lower()


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "bridge.cli", "--version"], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("swarmguard ")


def test_unknown_flag_is_a_clear_error():
    result = CliRunner().invoke(app, ["--no-such-flag"])
    assert result.exit_code != 0


def test_help_does_not_import_torch():
    # `swarmguard --help` must stay instant: heavy imports happen inside the commands.
    code = "import sys, bridge.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_every_subcommand_has_help():
    for cmd in ["train", "eval", "experiment", "sitl", "gateway", "fly", "replay", "demo"]:
        result = CliRunner().invoke(app, [cmd, "--help"])
        assert result.exit_code == 0, (cmd, result.output)
        assert "Usage" in result.output, cmd
