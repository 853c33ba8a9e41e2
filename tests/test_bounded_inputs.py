"""Disturbance inputs are bounded, negative vectors are written as they are, and the evaluate
commands drop nothing silently (issue 29 items 7 and 9)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fwuav_drake.cli import main
from fwuav_drake.disturbances import MAX_AIR_SPEED, MAX_SINES, Disturbance, OneCosineGust, SineTurbulence


def _evaluate(tmp_path: Path, capsys, *flags: str, out: str = "r.npz") -> tuple[int, str, str]:
    code = main(["evaluate", "policy", "--policy", "zero", "--out", str(tmp_path / out), "--n-ics", "2",
                 "--periods", "1", "--no-progress", *flags])
    o, e = capsys.readouterr()
    return code, o, e


@pytest.mark.parametrize("flags, words", [
    (["--turbulence", "0.1,0,0", "--turbulence-sines", "1000000000000"], f"<= {MAX_SINES}"),
    (["--turbulence", "0.1,0,0", "--turbulence-sines", "0"], "expected an integer >= 1"),
    (["--turbulence", "0.1,0,0", "--turbulence-seed", "-1"], "--turbulence-seed"),
    (["--wind-direction", "1e200,0,0", "--wind-speed", "1e300"], "wind speed"),
    (["--wind", "1e200,0,0"], f"at most {MAX_AIR_SPEED:g} m/s"),
    (["--wind", "0,101,0"], f"at most {MAX_AIR_SPEED:g} m/s"),
    (["--gust", "0,0.1,0,0,1e9"], "gust peak must be at most"),
    (["--turbulence", "1e6,0,0"], "turbulence rms must be at most"),
    (["--wind-direction", "-x", "--wind-speed", "0.1"], "goes after '='"),
])
def test_out_of_range_disturbances_are_one_line_before_any_work(flags, words, tmp_path, capsys) -> None:
    code, _, err = _evaluate(tmp_path, capsys, *flags)
    assert code == 2 and words in err and err.count("\n") == 1, err
    assert not (tmp_path / "r.npz").exists()


def test_a_huge_direction_is_normalised_not_zeroed() -> None:
    d = Disturbance.steady_wind(0.1, (1e200, 0.0, 0.0))
    assert d.wind == (0.1, 0.0, 0.0) and not d.is_zero
    assert Disturbance.steady_wind(0.1, (1e-300, 1e-300, 0.0)).wind == pytest.approx((0.1 / np.sqrt(2),) * 2 + (0.0,))
    with pytest.raises(ValueError, match="turbulence n_sines must be an integer in 1 .. 10000"):
        SineTurbulence(rms=(0.1, 0, 0), n_sines=10**12)
    with pytest.raises(ValueError, match="gust peak"):
        OneCosineGust(start=0, duration=1, peak=(0, 0, MAX_AIR_SPEED * 1.01))


@pytest.mark.parametrize("flags, key, value", [
    (["--wind", "-0.1,0,0"], "wind", [-0.1, 0.0, 0.0]),
    (["--wind", "-1e-1,0,-0.05"], "wind", [-0.1, 0.0, -0.05]),
    (["--gust", "0,0.05,-0.1,0,0"], "gusts", [{"start": 0.0, "duration": 0.05, "peak": [-0.1, 0.0, 0.0]}]),
    (["--turbulence", "0.01,0,0", "--wind-speed", "0.1", "--wind-direction", "-1,0,0"], "wind", [-0.1, 0.0, 0.0]),
])
def test_negative_vectors_are_taken_as_written(flags, key, value, tmp_path, capsys) -> None:
    code, out, err = _evaluate(tmp_path, capsys, *flags)
    assert code == 0, err
    assert json.loads(out)["disturbance"][key] == value


def test_evaluate_policy_out_must_be_npz(tmp_path, capsys) -> None:
    (tmp_path / "d.npz").mkdir()
    for out, words in (("a.txt", "must name a .npz file (ending in .npz)"), ("d.npz", "not a directory")):
        code, _, err = _evaluate(tmp_path, capsys, out=out)
        assert code == 2 and words in err and err.count("\n") == 1, err
    assert not (tmp_path / "a.txt").exists() and not any((tmp_path / "d.npz").iterdir())


def test_a_policy_name_given_twice_is_refused(tmp_path, capsys) -> None:
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    code = main(["evaluate", "robustness", "--policy", f"c={a}", "--policy", f"c={b}", "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--policy names 'c' twice" in err and str(a) in err


@pytest.mark.parametrize("text, words", [('{"format": "fwuav-expert-dataset",\n "shards": ', "is not valid JSON"),
                                         ("[1, 2]", "does not hold a JSON object (it holds a list)")])
def test_the_pipeline_reads_a_data_set_manifest_as_a_json_object(text, words, tmp_path, capsys) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.json").write_text(text)
    rc = main(["pipeline", "--tiny", "--data-source", "auto", "--variant", "reference", "--data-dir", str(data),
               "--workdir", str(tmp_path / "w"), "--no-progress", "--methods", "bc"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert f"data-set manifest {data / 'manifest.json'} {words}" in err
    assert not any((tmp_path / "w" / "reference").glob("*/stage.json"))
