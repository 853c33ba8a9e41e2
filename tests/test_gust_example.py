"""``examples/gust_in_drake.py``: a learned policy flown through a 1-cosine gust in the Drake Diagram.
Its period errors equal the batched evaluator's, an error-integral checkpoint flies with ``z`` as
the controller's discrete state, the page names the run and frames the insect in headless
Chromium, and bad input is one line."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from _meshcat_pages import animation_tracks, browser_path, check_insect_framed, html_commands, screenshot
from fwuav_drake.disturbances import OneCosineGust
from lab.error_integral import ErrorIntegral
from learn.checkpoints import load_policy, load_policy_on_its_orbit, read_policy_metadata, save_policy
from learn.evaluation import ClosedLoopConfig, simulate_closed_loop
from lab.integral_policy import with_error_integral

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "gust_in_drake.py"
PERIODS = 3
SHORT = ["--gust-start", "0.02", "--gust-duration", "0.12", "--periods", str(PERIODS)]  # the gust: periods 0-1


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("gust_in_drake", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def coil(example):
    return load_policy_on_its_orbit(example.DEFAULT_POLICY)


def _evaluator_errors(policy, orbit, run) -> np.ndarray:
    return simulate_closed_loop(policy, orbit, orbit.X0, ClosedLoopConfig(periods=PERIODS),
                                disturbance=run["disturbance"]).period_errors


def test_the_shipped_policy_through_a_gust_matches_the_evaluator_and_the_page_frames_it(example, coil, tmp_path, capsys):
    run = example.main([*SHORT, "--out", str(tmp_path / "gust.html")])
    out = capsys.readouterr().out
    assert run["disturbance"].gusts == (OneCosineGust(start=0.02, duration=0.12, peak=(0.0, 0.05, 0.0)),)
    policy, orbit = coil
    evaluator = _evaluator_errors(policy, orbit, run)
    np.testing.assert_allclose(run["period_errors"], evaluator, rtol=0, atol=1e-9)
    assert run["period_errors"][2] > 0.2  # the gust moved it off the orbit COIL holds in still air
    rows = [ln.split() for ln in out.splitlines() if ln.split() and ln.split()[0].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(PERIODS + 1))
    np.testing.assert_allclose([float(r[3]) for r in rows], evaluator, rtol=1e-6, atol=1e-12)  # the printed errors
    assert max(float(r[2]) for r in rows) == pytest.approx(0.05, abs=1e-3)  # the largest air speed: the peak

    page = run["page"]
    title = ("coil policy consistent/smooth-expert/train-coil/policy.pt, consistent model, "
             f"1-cosine gust (0, 0.05, 0) m/s at 0.02 s for 0.12 s, {PERIODS} periods")
    assert run["title"] == title and f"<title>{title}</title>" in page.read_text()
    keys = animation_tracks(html_commands(page))["/fwuav/body"][".position"]
    # frames of the whole run, 10x slower than real time, at the recording's 64 frames per second
    assert keys[-1]["time"] / 64.0 == pytest.approx(10.0 * PERIODS * run["closed_loop"].model.period, abs=2 / 64.0)
    assert len(keys) > 0.9 * keys[-1]["time"]
    browser = browser_path()
    if browser is None:
        pytest.skip("no headless Chromium on this machine")
    for ms in (900, 2400):  # the page clock, 10x slower: during the gust and after it
        check_insect_framed(screenshot(browser, page, tmp_path / f"gust_{ms}.png", ms))


def test_an_error_integral_checkpoint_flies_with_z_as_controller_state(example, coil, tmp_path):
    policy, orbit = coil
    spec = ErrorIntegral()
    wide = with_error_integral(policy, spec)
    with torch.no_grad():  # non-zero integral weights, so z changes the slopes
        wide.network.W1[:, 12:] = 0.05
    path = save_policy(wide, tmp_path / "integral" / "policy.pt")
    assert read_policy_metadata(path)["kind"] == "integral"
    run = example.main(["--policy", str(path), *SHORT, "--out", str(tmp_path / "integral.html")])
    controller = run["closed_loop"].controller
    assert controller.policy_state == spec and controller.policy_state_index is not None
    params = run["trajectory"].parameters
    z = np.array(params["policy_states"])
    np.testing.assert_allclose(z, spec.along(np.array(params["policy_errors"])), rtol=0, atol=1e-12)
    assert np.max(np.abs(z)) > 0.1
    loaded = load_policy(path, orbit=orbit)
    np.testing.assert_allclose(run["period_errors"], _evaluator_errors(loaded, orbit, run), rtol=0, atol=1e-9)
    # the integral acts: the same gust gives another run than the state-feedback policy's
    assert np.max(np.abs(run["period_errors"] - _evaluator_errors(policy, orbit, run))) > 1e-4


@pytest.mark.parametrize("args, words", [
    (["--gust-peak", "0,a,0"], "--gust-peak must be three numbers VX,VY,VZ [m/s], got '0,a,0'"),
    (["--gust-peak", "0,nan,0"], "gust peak must be three finite numbers"),
    (["--gust-duration", "0"], "gust duration [s] must be positive"),
    (["--gust-start", "-0.1"], "gust start [s] must be non-negative"),
    (["--periods", "0"], "--periods must be a positive integer"),
    (["--policy", "missing.pt"], "missing.pt"),
])
def test_bad_input_is_one_line_before_any_work(example, tmp_path, args, words):
    with pytest.raises(SystemExit) as exit_:
        example.main([*args, "--out", str(tmp_path / "never.html")])
    message = str(exit_.value.code)
    assert words in message and "\n" not in message and message.startswith("gust_in_drake.py: error: ")
    assert not (tmp_path / "never.html").exists()
