"""The committed artefacts made on the verbatim reference orbit (``*-verbatim-orbit``) after the
reference variant's default orbit became ``reference-cg4``: they keep their own orbit (read from
their metadata) wherever no orbit is given, still reproduce their documented numbers, and meeting
them with another orbit is refused in one line, never mixed silently."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from fwuav_drake.orbit import shipped_orbit, shipped_orbit_path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "expert" / "reference-verbatim-orbit"
POLICIES = ROOT / "data" / "policies" / "reference" / "paper-verbatim-orbit"
CG4_FILE = str(shipped_orbit_path("reference-cg4"))

#: Spectral radius of the closed-loop period map at X_d, lab/NOTES.md ("reference (verbatim orbit)" row;
#: Richardson differences at 1e-4 PV, below the lift-switch scale).
DOCUMENTED_RADIUS = {"bc": 5.64, "dagger": 1.15, "dart": 7.44, "coil": 5.66}


@pytest.fixture(scope="module")
def verbatim():
    if not (DATA / "manifest.json").exists() or not (POLICIES / "train-coil" / "policy.pt").exists():
        pytest.skip("no committed verbatim-orbit reference artefacts in this checkout")
    return shipped_orbit("reference-verbatim")


def _one_line_error(capsys, argv: list[str]) -> str:
    from fwuav_drake.cli import main

    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err
    return err


def test_policies_fly_their_stored_orbit_and_reproduce_the_documented_local_stability(verbatim):
    """Picked without an orbit, each policy's orbit is the verbatim one; on it the closed loop's
    spectral radius at X_d is the documented value, and COIL (f(0) = 0) leaves X_d by exactly the verbatim orbit's own drift, 0.0149."""
    from learn.checkpoints import load_policy, policy_orbit
    from learn.evaluation.local_stability import closed_loop_stability

    for method, radius in DOCUMENTED_RADIUS.items():
        path = POLICIES / f"train-{method}" / "policy.pt"
        orbit = policy_orbit(path, variant="reference")
        assert orbit.fingerprint() == verbatim.fingerprint()
        res = closed_loop_stability(load_policy(path, orbit=orbit), orbit)
        assert round(res["spectral_radius"], 2) == radius, method
        if method == "coil":
            assert res["offset_after_one_period"] == pytest.approx(0.0149, abs=5e-5)


def test_train_without_orbit_uses_the_data_sets_orbit(verbatim, tmp_path, capsys):
    from fwuav_drake.cli import main
    from learn.checkpoints import read_policy_metadata

    out = tmp_path / "bc.pt"
    assert main(["train", "bc", "--data", str(DATA), "--out", str(out), "--epochs", "1", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["orbit"] == "shipped:reference-verbatim"
    assert read_policy_metadata(out)["orbit"] == json.loads(json.dumps(verbatim.fingerprint()))


def test_train_with_another_orbit_is_one_line(verbatim, tmp_path, capsys):
    err = _one_line_error(capsys, ["train", "bc", "--data", str(DATA), "--orbit", CG4_FILE,
                                   "--out", str(tmp_path / "x.pt"), "--no-progress"])
    assert "belongs to another orbit" in err
    assert "made on the shipped orbit 'reference-verbatim'; the given orbit is the shipped 'reference-cg4'" in err
    assert not (tmp_path / "x.pt").exists()


def test_evaluate_without_orbit_uses_the_policys_orbit(verbatim, tmp_path, capsys):
    from fwuav_drake.cli import main
    from learn.evaluation import EvaluationResult

    out = tmp_path / "coil.npz"
    assert main(["evaluate", "policy", "--policy", str(POLICIES / "train-coil" / "policy.pt"), "--variant", "reference",
                 "--n-ics", "2", "--periods", "1", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    meta = EvaluationResult.load(out).metadata
    assert meta["orbit"] == json.loads(json.dumps(verbatim.fingerprint()))
    assert meta["orbit_path"] == "shipped:reference-verbatim"


def test_evaluate_with_another_orbit_is_one_line(verbatim, tmp_path, capsys):
    err = _one_line_error(capsys, ["evaluate", "policy", "--policy", str(POLICIES / "train-coil" / "policy.pt"),
                                   "--orbit", CG4_FILE, "--n-ics", "2", "--periods", "1",
                                   "--out", str(tmp_path / "x.npz"), "--no-progress"])
    assert "belongs to another orbit" in err and "'reference-verbatim'" in err and "'reference-cg4'" in err


def test_policies_of_different_or_unshipped_orbits_are_refused(verbatim, tmp_path, capsys):
    from learn.checkpoints import load_policy, policy_orbit, save_policy
    from learn.learned_policy import LearnedPolicy

    old = load_policy(POLICIES / "train-bc" / "policy.pt")
    cg4 = shipped_orbit("reference-cg4")

    def resaved(fingerprint: dict, name: str) -> Path:
        return save_policy(LearnedPolicy(old.network, scales=old.scales, variant="reference", orbit=fingerprint,
                                         algorithm="bc"), tmp_path / name)

    on_cg4 = resaved(cg4.fingerprint(), "cg4.pt")
    assert policy_orbit(on_cg4).fingerprint() == cg4.fingerprint()
    err = _one_line_error(capsys, ["evaluate", "proxy", "--policy", f"A={POLICIES / 'train-bc' / 'policy.pt'}",
                                   "--policy", f"B={on_cg4}", "--n-hardest", "1", "--n-spread", "0", "--periods", "1"])
    assert "trained on different orbits (the shipped 'reference-verbatim' and 'reference-cg4')" in err
    unshipped = resaved(dict(cg4.fingerprint(), frequency=cg4.frequency * 1.01), "other.pt")
    with pytest.raises(ValueError, match="made on an orbit that is not shipped .*give its orbit file"):
        policy_orbit(unshipped)
    with pytest.raises(ValueError, match="'reference' model variant, not 'consistent'"):
        policy_orbit(on_cg4, variant="consistent")


def test_the_learned_policy_example_flies_a_verbatim_policy_on_its_orbit(verbatim, tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(ROOT / "examples" / "learned_policy_in_drake.py"), "--policy",
                          str(POLICIES / "train-dagger" / "policy.pt"), "--periods", "1", "--out", "r.html"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "(reference model) on the shipped orbit 'reference-verbatim'" in out.stdout
