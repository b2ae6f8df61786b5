"""agents.shipped.trajectory: the shipped policies' step-by-step diagnostic, on a real shipped checkpoint."""

from __future__ import annotations

import io
import json
import math

import pytest

from agents.shipped.trajectory import main, trajectory


def test_trajectory_of_a_shipped_policy_reaches_its_landmarks():
    buf = io.StringIO()
    row = trajectory("coop_nav_n3", episodes=8, every=20, out=buf)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("step | to own landmark (m)") and lines[-1].startswith("next command: speed")
    assert [ln.split("|")[0].strip() for ln in lines[1:-1]] == ["0", "20", "40", "59"]
    assert row["unit"] == "m" and row["step"] == 59 and row["episodes"] == 8
    assert all(math.isfinite(row[k]) for k in ("own_landmark", "coverage", "speed", "command_speed", "command_cosine"))
    first = float(lines[1].split("|")[1])
    assert row["own_landmark"] < 0.5 * first  # the shipped N = 3 policy navigates: it ends far closer than it started
    assert 0 < row["command_speed"] <= 5.0 + 1e-4 and -1.0 <= row["command_cosine"] <= 1.0


def test_cli_json_line_and_bad_input(capsys):
    assert main(["coop_nav_n3", "--episodes", "2", "--every", "100"]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["episodes"] == 2
    assert main(["/nonexistent/run"]) == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(ValueError, match=">= 1"):
        trajectory("coop_nav_n3", episodes=0)
