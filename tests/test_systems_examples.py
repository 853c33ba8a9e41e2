"""The Drake-systems examples run and produce what they promise."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(script: str, *args: str, cwd: Path) -> str:
    out = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_closed_loop_by_hand_example(tmp_path):
    text = run("closed_loop_by_hand.py", "--periods", "2", "--steps-per-period", "20", cwd=tmp_path)
    assert "simulated 2 periods (40 CG4 steps" in text
    ends = text.split("Delta at the period ends [rad]:")[1].splitlines()[0]
    assert all(abs(float(v)) < 1e-15 for v in ends.strip(" []").split(","))  # zero-sum schedule


def test_hover_replay_example_writes_an_html_animation(tmp_path):
    text = run("hover_replay.py", "--out", "replay.html", "--periods", "1", "--steps-per-period", "20", cwd=tmp_path)
    page = tmp_path / "replay.html"
    assert "wrote" in text and page.exists()
    html = page.read_text()
    assert "<html" in html and html.count("data:application/octet-binary;base64,") >= 5
