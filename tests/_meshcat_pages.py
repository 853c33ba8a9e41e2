"""Reading a Meshcat static HTML page as a test sees it: its embedded commands, and a screenshot in
headless Chromium with the insect's and the ground grid's pixels (``tests/test_meshcat.py``,
``tests/test_gust_example.py``)."""
from __future__ import annotations

import base64
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest


def html_commands(path: Path) -> list[dict]:
    """The msgpack commands embedded in a Meshcat static HTML page."""
    msgpack = pytest.importorskip("msgpack")
    blobs = re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", path.read_text())
    return [msgpack.unpackb(base64.b64decode(b), strict_map_key=False) for b in blobs]


def animation_tracks(commands: list[dict]) -> dict[str, dict[str, list]]:
    anims = [c for c in commands if c.get("type") == "set_animation"]
    assert len(anims) == 1, "the page must hold exactly one animation"
    out: dict[str, dict[str, list]] = {}
    for a in anims[0]["animations"]:
        out[a["path"]] = {t["name"]: t["keys"] for t in a["clip"]["tracks"]}
    return out


def browser_path() -> str | None:
    names = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")
    return next((shutil.which(b) for b in names if shutil.which(b)), None)


def screenshot(browser: str, page: Path, png: Path, virtual_ms: int) -> np.ndarray:
    import matplotlib.image as mpimg

    profile = png.parent / f"profile-{png.stem}"  # a fresh profile: no state from other runs
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                    "--no-first-run", "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
                    "--use-gl=swiftshader", "--enable-unsafe-swiftshader", f"--screenshot={png}",
                    "--window-size=600,450", f"--virtual-time-budget={virtual_ms}", page.as_uri()],
                   check=True, timeout=120, capture_output=True)
    return mpimg.imread(png)[..., :3]


def insect_pixels(img: np.ndarray) -> np.ndarray:
    """Wings (orange, darker where a wing is in shade) and thorax/abdomen (dark brown) as a boolean mask."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    orange = (r > 0.6) & (r > g + 0.2) & (g > 0.25) & (g < 0.75) & (b < 0.35)
    brown = (r < 0.45) & (r > g + 0.05) & (g > b) & (b < 0.25)
    return orange | brown


def ground_pixels(img: np.ndarray) -> np.ndarray:
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > 0.35) & (b > r + 0.15) & (b > g + 0.1)


def check_insect_framed(img: np.ndarray) -> None:
    """Assert that the insect is drawn, inside the view with a margin and across a good part of its
    width, and that the ground grid is in view below it (not a ceiling)."""
    insect, ground = insect_pixels(img), ground_pixels(img)
    rows, cols = np.nonzero(insect)
    height, width = insect.shape
    assert rows.size > 2000, "the insect is not drawn"
    assert rows.min() > 0 and cols.min() > 0 and rows.max() < height - 1 and cols.max() < width - 1, "the insect leaves the view"
    assert (cols.max() - cols.min()) > 0.3 * width, "the insect is too small in the view"
    g_rows = np.nonzero(ground)[0]
    assert g_rows.size > 1000, "no ground grid in view"
    assert np.mean(g_rows > np.median(rows)) > 0.7
    assert np.any(ground[rows.max() + 1:])
