"""The Drake-systems examples run and produce what they promise."""
from __future__ import annotations

import re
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


SHIPPED_COIL = Path(__file__).resolve().parents[1] / "data" / "policies" / "consistent" / "smooth-expert" / "train-coil" / "policy.pt"


def test_learned_policy_example_flies_the_shipped_policy_on_its_own_variant(tmp_path):
    text = run("learned_policy_in_drake.py", "--policy", str(SHIPPED_COIL), "--periods", "2", "--out", "r.html",
               cwd=tmp_path)
    assert "(consistent model)" in text
    rows = [ln.split() for ln in text.splitlines() if ln.strip()[:1].isdigit()]
    assert [r[0] for r in rows] == ["0", "1", "2"]
    assert float(rows[2][1]) < float(rows[0][1])  # the learned policy reduces the error
    assert "<title>coil policy, consistent model, initial error 0.5, 2 periods</title>" in (tmp_path / "r.html").read_text()


SHIPPED_ENSEMBLE = SHIPPED_COIL.parents[3] / "reference" / "smooth-ensemble-edge" / "train-dart" / "policy.pt"


def test_learned_policy_example_flies_a_shipped_ensemble_on_the_reference_model(tmp_path):
    from learn.checkpoints import recommended_policy

    assert recommended_policy("reference", "dart") == SHIPPED_ENSEMBLE  # the example flies what recommended.json names
    text = run("learned_policy_in_drake.py", "--recommended", "--variant", "reference", "--algorithm", "dart",
               "--periods", "2", "--out", "r.html", cwd=tmp_path)
    assert "(reference model)" in text
    # per period: k, learned start (largest), nominal start (largest)
    rows = [[float(v) for v in re.findall(r"nan|[0-9.]+(?:e[-+]?[0-9]+)?", ln)] for ln in text.splitlines()
            if ln.strip()[:1].isdigit()]
    assert [r[0] for r in rows] == [0, 1, 2]
    assert rows[2][1] < 0.5 * rows[0][1]  # the mean of twenty DART fits pulls the error in
    assert not rows[2][3] <= rows[0][3]  # where the zero policy does not (it grows, or is nan)
    assert "<title>dart policy (mean of 20 networks), reference model," in (tmp_path / "r.html").read_text()


def test_learned_policy_example_reports_a_mismatch_or_a_bad_file_in_one_line(tmp_path):
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    for args, needle in ((("--policy", str(SHIPPED_COIL), "--variant", "reference"), "'consistent' model variant, not 'reference'"),
                         (("--policy", str(tmp_path / "bad.pt")), "not a policy checkpoint (or corrupt): ")):
        out = subprocess.run([sys.executable, str(EXAMPLES / "learned_policy_in_drake.py"), *args], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 1
        assert out.stderr.count("\n") == 1 and needle in out.stderr, out.stderr
