"""``examples/direct_transcription_climb.py``: Drake's ``DirectTranscription`` on the plant solves a
climb whose solution the plain integrator reproduces (slow: SNOPT on AutoDiffXd constraints takes
minutes), and the example refuses bad settings in one line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "direct_transcription_climb.py"


def test_bad_settings_are_refused_in_one_line(tmp_path):
    out = subprocess.run([sys.executable, str(SCRIPT), "--climb", "-0.001"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and "--climb must be in (0, 0.05) m" in out.stderr


@pytest.mark.slow
def test_the_transcription_solves_a_climb_that_the_integrator_reproduces(tmp_path):
    out = subprocess.run([sys.executable, str(SCRIPT), "--climb", "0.0005", "--periods", "1", "--steps-per-period",
                          "10", "--json", "climb.json"], cwd=tmp_path, capture_output=True, text=True, timeout=3000)
    assert out.returncode == 0, out.stderr
    r = json.loads((tmp_path / "climb.json").read_text())
    dt = r["direct_transcription"]
    assert dt["success"] and dt["replay_max_state_difference"] < 1e-6
    assert dt["cost"] < r["open_loop_cost"]  # it optimised the cost it is judged by
    assert r["mpc"]["accepted"] == [True]
