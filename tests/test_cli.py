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
    out = subprocess.run([sys.executable, "-m", "bridge.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("swarmguard ")


def test_unknown_flag_is_a_clear_error():
    result = CliRunner().invoke(app, ["--no-such-flag"])
    assert result.exit_code != 0
