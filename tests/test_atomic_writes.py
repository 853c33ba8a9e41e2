"""Every file the project writes goes through ``fwuav_drake/fileio.py``'s atomic writer: a temporary
file renamed over the target, so a link at the target is replaced, never written through."""
from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fwuav_drake", "expert", "learn")
# in-place writes; a call that renders into an in-memory buffer (``buf``) is fine
IN_PLACE = re.compile(r"\.write_text\(|\.write_bytes\(|shutil\.copy(file|2|tree)?\(|\.savefig\((?!buf)|"
                      r"np\.savez?(_compressed)?\((?!buf)|torch\.save\((?!\w+, buf)|open\([^)]*[\"'][wax]b?\+?[\"']")
# the writer itself (its temporary file, made by mkstemp)
ALLOWED = {("fwuav_drake/fileio.py", 'os.fdopen(fd, "wb")')}


def test_no_module_writes_a_file_in_place() -> None:
    hits = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            for n, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if IN_PLACE.search(code) and not any(rel == f and s in code for f, s in ALLOWED):
                    hits.append(f"{rel}:{n}: {line.strip()}")
    assert not hits, "writes that bypass fwuav_drake.fileio:\n" + "\n".join(hits)


def _dangling(tmp_path: Path, target: Path) -> Path:
    outside = tmp_path / "outside" / "victim"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.symlink_to(outside)
    return outside


def test_the_evaluation_manifest_replaces_a_dangling_link(reference_orbit, tmp_path: Path) -> None:
    from learn.evaluation import ClosedLoopConfig, LinearPolicy, evaluation_initial_conditions, run_evaluation

    few = evaluation_initial_conditions(reference_orbit).kept_only().subsample(2)
    parts = tmp_path / "x.npz.parts"
    manifest = parts / "manifest.json"
    outside = _dangling(tmp_path, manifest)
    policy = LinearPolicy(gain=np.zeros((60, 12)))
    run_evaluation(policy, reference_orbit, few, ClosedLoopConfig(periods=1), parts_dir=parts, progress=False)
    assert not outside.exists() and not (tmp_path / "outside").exists()
    assert manifest.is_file() and not manifest.is_symlink()
    # a parts folder that is itself a link is refused in one line
    linked = tmp_path / "y.npz.parts"
    (tmp_path / "elsewhere").mkdir()
    linked.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="symbolic link") as err:
        run_evaluation(policy, reference_orbit, few, ClosedLoopConfig(periods=1), parts_dir=linked, progress=False)
    assert "\n" not in str(err.value) and not any((tmp_path / "elsewhere").iterdir())


def test_proxy_and_screen_out_replace_a_link(tmp_path: Path) -> None:
    from learn.commands.evaluate_proxy import write_result

    out = tmp_path / "r.json"
    victim = tmp_path / "victim.json"
    victim.write_text("precious\n")
    out.symlink_to(victim)
    write_result({"x": 1.0}, SimpleNamespace(out=str(out)), SimpleNamespace(variant="reference"), {})
    assert victim.read_text() == "precious\n" and not out.is_symlink() and '"x": 1.0' in out.read_text()


def test_the_orbit_plot_replaces_a_link(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from expert.orbit_plot import plot_orbit
    from fwuav_drake.orbit import shipped_orbit

    out = tmp_path / "orbit.png"
    outside = _dangling(tmp_path, out)
    plot_orbit(shipped_orbit("consistent"), out, steps_per_period=20)
    assert not outside.exists() and out.is_file() and not out.is_symlink()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
