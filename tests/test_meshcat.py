"""Meshcat geometry, recording and the standalone HTML replay."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _meshcat_pages import animation_tracks, browser_path, check_insect_framed, html_commands, screenshot
from fwuav_drake.systems import build_closed_loop, simulate_diagram
from fwuav_drake.visualization import (
    FRAME_NAMES,
    make_meshcat,
    publish_recording,
    replay_trajectory,
    save_html,
    wing_mesh,
)

K = 20


@pytest.fixture(scope="module")
def meshcat():
    return make_meshcat()


def test_meshcat_binds_to_localhost(meshcat):
    assert meshcat.web_url().startswith("http://localhost:")


def test_wing_mesh_area_matches_the_morphology(reference_model):
    """The triangle mesh from the edge polynomials has the wing area S of the morphology."""
    m = reference_model.morphology
    for side, sign in (("right", 1.0), ("left", -1.0)):
        v, f = wing_mesh(m, side, stations=400)
        a, b, c = (v[:, f[i]] for i in range(3))
        area = 0.5 * np.linalg.norm(np.cross((b - a).T, (c - a).T), axis=1).sum()
        np.testing.assert_allclose(area, m.S, rtol=1e-4)
        assert np.all(sign * v[1] >= 0)  # the right wing spans +y of its frame, the left -y
        np.testing.assert_allclose((sign * v[1]).max(), m.l, rtol=1e-12)
        np.testing.assert_array_equal(v[2], 0.0)


def test_html_replay_holds_the_animation_of_body_and_wings(tmp_path, meshcat, reference_orbit):
    cl = build_closed_loop(orbit=reference_orbit, steps_per_period=K)
    traj = simulate_diagram(cl, periods=1)
    replay_trajectory(meshcat, cl.model, traj, playback_slowdown=50.0)
    page = save_html(meshcat, tmp_path / "replay.html")
    commands = html_commands(page)
    objects = {c["path"] for c in commands if c.get("type") == "set_object"}
    assert {"/fwuav/body/thorax", "/fwuav/right_wing/planform", "/fwuav/left_wing/planform",
            "/fwuav/abdomen/shape"} <= objects
    tracks = animation_tracks(commands)
    for name in FRAME_NAMES:
        keys = tracks[f"/fwuav/{name}"]
        assert len(keys[".position"]) == len(keys[".quaternion"]) == K + 1
    # The wings flap: their recorded attitude changes a lot over the period; the body barely.
    def spread(name):
        q = np.array([k["value"] for k in tracks[f"/fwuav/{name}"][".quaternion"]])
        return np.max(np.linalg.norm(q - q[0], axis=1))

    assert spread("right_wing") > 0.5 and spread("left_wing") > 0.5
    assert spread("body") < 0.2
    # keyframe times follow the slowed-down simulation time
    times = [k["time"] for k in tracks["/fwuav/body"][".position"]]
    fps = 64.0
    np.testing.assert_allclose(np.array(times) / fps, 50.0 * traj.t, atol=1.0 / fps)


def test_visualizer_in_the_diagram_records_frames(tmp_path, meshcat, reference_orbit):
    meshcat.Delete()
    meshcat.DeleteRecording()
    cl = build_closed_loop(orbit=reference_orbit, steps_per_period=K, meshcat=meshcat,
                           visualizer_options={"playback_slowdown": 50.0, "prefix": "live"})
    meshcat.StartRecording(frames_per_second=64.0, set_visualizations_while_recording=False)
    simulate_diagram(cl, periods=1)
    publish_recording(meshcat)
    tracks = animation_tracks(html_commands(save_html(meshcat, tmp_path / "live.html")))
    for name in ("body", "right_wing", "left_wing"):
        # published at every step from t = 0; the final time t = T is the next step's start
        assert len(tracks[f"/live/{name}"][".quaternion"]) >= K


def test_cli_simulate_with_policy_writes_html_and_npz(tmp_path):
    from fwuav_drake.cli import main

    out, page = tmp_path / "run.npz", tmp_path / "run.html"
    assert main(["simulate", "--variant", "reference", "--policy", "zero", "--periods", "1",
                 "--steps-per-period", str(K), "--out", str(out), "--html", str(page)]) == 0
    data = np.load(out)
    meta = json.loads(str(data["metadata"]))
    assert meta["engine"] == "drake-diagram" and meta["policy"] == "zero"
    assert data["X"].shape == (K + 1, 18) and data["applied_slopes"].shape == (1, 60)
    assert len(animation_tracks(html_commands(page))["/fwuav/right_wing"][".quaternion"]) == K + 1


def test_headless_chromium_replay_frames_the_insect_above_the_ground(tmp_path, meshcat, reference_orbit):
    """The insect fills a good part of the view without leaving it, the ground grid lies below it
    (the model's e3 points down, the scene is drawn z-up), and the page names the run."""
    browser = browser_path()
    if browser is None:
        pytest.skip("no headless Chromium on this machine")
    cl = build_closed_loop(orbit=reference_orbit, steps_per_period=K)
    replay_trajectory(meshcat, cl.model, simulate_diagram(cl, periods=1))
    page = save_html(meshcat, tmp_path / "framed.html", title="zero policy, reference model, 1 period")
    assert "<title>zero policy, reference model, 1 period</title>" in page.read_text()
    assert 'id="fwuav-caption"' in page.read_text()
    for ms in (1200, 2600):  # two phases of the wing beat
        check_insect_framed(screenshot(browser, page, tmp_path / f"framed_{ms}.png", ms))


def test_headless_chromium_screenshot_shows_flapping_wings(tmp_path, meshcat, reference_orbit):
    browser = browser_path()
    if browser is None:
        pytest.skip("no headless Chromium on this machine")
    cl = build_closed_loop(orbit=reference_orbit, steps_per_period=K)
    replay_trajectory(meshcat, cl.model, simulate_diagram(cl, periods=1))
    page = save_html(meshcat, tmp_path / "shot.html")
    early = screenshot(browser, page, tmp_path / "early.png", 1200)
    late = screenshot(browser, page, tmp_path / "late.png", 3300)

    def wing_pixels(img):  # the wings are drawn orange
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        return np.sum((r > 0.7) & (g > 0.3) & (g < 0.75) & (b < 0.35))

    assert wing_pixels(early) > 500 and wing_pixels(late) > 500
    # 2.1 s apart in the page's clock: the wings have moved (the animation plays)
    assert np.mean(np.any(np.abs(early - late) > 0.1, axis=-1)) > 0.005
