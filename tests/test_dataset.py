"""Expert data sets: reproducibility, filtering, kill-safety (SIGKILL + resume), Dask = process pool,
corrupt shards and mismatched orbits. A reduced MPC (20 steps per period, 8 SQP iterations,
2 periods, 4 initial conditions) keeps the runs short; the machinery is the same."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from expert.mpc_dataset import generate_dataset, load_dataset, sample_initial_conditions
from expert.mpc import MPCConfig

FAST = MPCConfig(solver="sqp", major_iterations_limit=8, steps_per_period=20, major_feasibility_tolerance=0.05,
                 max_defect=0.05)  # what the CLI flags below give
ARGS = dict(n_ics=3, seed=11, periods=2, n_zero=5, progress=False)
CLI = ["--variant", "reference", "--n-ics", "3", "--seed", "11", "--periods", "2", "--n-zero", "5",
       "--solver", "sqp", "--major-iterations", "8", "--steps-per-period", "20", "--feasibility-tolerance", "0.05",
       "--no-progress"]


def _same(a, b) -> None:
    for k in ("inputs", "targets", "states", "ic_index", "period", "cost", "error_start", "error_end", "is_zero"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    np.testing.assert_array_equal(a.run_accepted, b.run_accepted)


@pytest.fixture(scope="module")
def made(tmp_path_factory, reference_orbit):
    out = tmp_path_factory.mktemp("ds") / "ref"
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, workers=1, **ARGS)
    return out


def test_same_seed_gives_the_same_initial_conditions(reference_orbit):
    a = sample_initial_conditions(reference_orbit, 6, 3)
    b = sample_initial_conditions(reference_orbit, 9, 3)
    np.testing.assert_array_equal(a, b[:6])  # IC i does not depend on n_ics
    assert not np.array_equal(a, sample_initial_conditions(reference_orbit, 6, 4))
    with pytest.raises(ValueError, match="n_ics"):
        sample_initial_conditions(reference_orbit, 0, 3)


def test_dataset_content_follows_the_pair_rule(made, reference_orbit):
    ds = load_dataset(made, orbit=reference_orbit, variant="reference", allow_incomplete=False)
    assert ds.manifest["complete"] is True
    assert sorted(os.listdir(made / "shards")) == [f"ic_{i:06d}.npz" for i in range(3)]
    assert ds.inputs.shape == (ds.n_pairs, 12) and ds.targets.shape == (ds.n_pairs, 60)
    assert int(ds.is_zero.sum()) == 5 and np.all(ds.inputs[ds.is_zero] == 0) and np.all(ds.targets[ds.is_zero] == 0)
    e = ~ds.is_zero
    assert e.sum() > 0
    assert np.all(ds.error_end[e] < ds.error_start[e])
    assert np.all(np.isfinite(ds.inputs)) and np.all(np.isfinite(ds.targets))
    # Inputs are the normalised errors of the stored states.
    from fwuav_drake.tracking import normalised_error

    np.testing.assert_allclose(normalised_error(ds.states[e], reference_orbit.X0[None], reference_orbit.scales),
                               ds.inputs[e], atol=1e-12)
    info = json.loads(subprocess.run([sys.executable, "-m", "fwuav_drake.cli", "expert", "info", str(made)],
                                     capture_output=True, text=True, check=True).stdout)
    for k in ("n_pairs", "n_zero_pairs", "variant", "acceptance_rate", "median_solve_s"):
        assert k in info
    assert info["n_pairs"] == ds.n_pairs and info["n_zero_pairs"] == 5 and info["variant"] == "reference"
    assert json.loads((made / "summary.json").read_text())["n_pairs"] == ds.n_pairs


def test_rerun_with_same_arguments_redoes_nothing(made, reference_orbit, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(made, out)
    before = {p.name: p.read_bytes() for p in (out / "shards").iterdir()}
    calls = []
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, workers=1, on_shard=calls.append, **ARGS)
    assert calls == []
    assert {p.name: p.read_bytes() for p in (out / "shards").iterdir()} == before


@pytest.mark.slow
def test_interrupted_run_is_incomplete_then_resumes_to_the_same_data_set(made, reference_orbit, tmp_path):
    out = tmp_path / "partial"

    def stop(i):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, workers=1, on_shard=stop, **ARGS)
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] is False and len(man["shards"]) == 1
    assert json.loads(subprocess.run([sys.executable, "-m", "fwuav_drake.cli", "expert", "info", str(out)],
                                     capture_output=True, text=True, check=True).stdout)["complete"] is False
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, workers=1, **ARGS)
    _same(load_dataset(out), load_dataset(made))


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_equals_uninterrupted(made, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fwuav_drake.cli", "expert", "dataset", "--out", str(out), "--workers", "1", *CLI]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "shards").exists() or len(list((out / "shards").glob("*.npz"))) < 1:
        time.sleep(0.05)
        if time.time() > deadline:
            break
    os.killpg(proc.pid, signal.SIGKILL)  # the whole process group of this test's own child
    proc.wait()
    n_before = len(list((out / "shards").glob("ic_*.npz")))
    assert 1 <= n_before < 3
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    names = sorted(p.name for p in (out / "shards").glob("ic_*.npz"))
    assert names == [f"ic_{i:06d}.npz" for i in range(3)]  # nothing lost, nothing duplicated
    assert not list((out / "shards").glob("*.tmp")) and not list((out / "shards").glob("*.corrupt"))
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] is True and sorted(man["shards"]) == names
    assert man["mpc"] == json.loads((made / "manifest.json").read_text())["mpc"]  # same settings via the CLI
    _same(load_dataset(out), load_dataset(made))


@pytest.mark.slow
def test_dask_local_cluster_equals_process_pool(made, reference_orbit, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster:
        out = tmp_path / "dask"
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, scheduler=cluster.scheduler_address, **ARGS)
    _same(load_dataset(out), load_dataset(made))


def test_corrupt_shard_gives_a_clear_error_and_the_rest_stays_intact(made, reference_orbit, tmp_path):
    out = tmp_path / "corrupt"
    shutil.copytree(made, out)
    bad = out / "shards" / "ic_000002.npz"
    bad.write_bytes(bad.read_bytes()[:100])
    others = {p.name: p.read_bytes() for p in (out / "shards").iterdir() if p.name != bad.name}
    with pytest.raises(ValueError, match="ic_000002.npz is corrupt"):
        load_dataset(out)
    assert {p.name: p.read_bytes() for p in (out / "shards").iterdir() if p.name != bad.name} == others
    # Resuming sets the corrupt shard aside and recomputes only it.
    calls = []
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, workers=1, on_shard=calls.append, **ARGS)
    assert calls == [2] and (out / "shards" / "ic_000002.npz.corrupt").exists()
    _same(load_dataset(out), load_dataset(made))


def test_other_orbit_or_variant_is_refused_by_name(made, reference_orbit, tmp_path):
    from fwuav_drake.orbit import default_orbit

    try:
        consistent = default_orbit("consistent")
    except FileNotFoundError:
        pytest.skip("no consistent orbit shipped")
    with pytest.raises(ValueError, match="variant"):
        load_dataset(made, orbit=consistent)
    with pytest.raises(ValueError, match="variant"):
        load_dataset(made, variant="consistent")
    out = tmp_path / "copy"
    shutil.copytree(made, out)
    with pytest.raises(ValueError, match="variant"):
        generate_dataset(orbit=consistent, out=out, config=FAST, workers=1, **ARGS)
    with pytest.raises(ValueError, match="seed"):
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, workers=1, **dict(ARGS, seed=12))


def test_expert_policy_reconstructs_states_from_errors(reference_orbit):
    from expert.expert_policy import ExpertPolicy, states_from_errors
    from fwuav_drake.tracking import normalised_error

    e = np.random.default_rng(0).uniform(-1, 1, (4, 12))
    X = states_from_errors(e, reference_orbit)
    np.testing.assert_allclose(normalised_error(X, reference_orbit.X0[None], reference_orbit.scales), e, atol=1e-12)
    pol = ExpertPolicy(orbit=reference_orbit, config=FAST)
    assert pol.wants_state is True
    with pytest.raises(ValueError, match="not finite"):
        pol.label(np.full((1, 18), np.nan))


@pytest.mark.slow
def test_expert_policy_labels_a_batch_in_parallel_like_serially(reference_orbit):
    from expert.expert_policy import ExpertPolicy
    from fwuav_drake.executors import open_executor

    X = sample_initial_conditions(reference_orbit, 2, 5)
    serial = ExpertPolicy(orbit=reference_orbit, config=FAST, seed=3).label(X)
    with open_executor(workers=2) as pool:  # spawned: a fork after the compiled kernel ran is unsafe
        parallel = ExpertPolicy(orbit=reference_orbit, config=FAST, seed=3, executor=pool).label(X)
    np.testing.assert_array_equal(serial.slopes, parallel.slopes)
    np.testing.assert_array_equal(serial.accepted, parallel.accepted)
    assert serial.slopes.shape == (2, 60)


def test_a_second_writer_is_refused_while_the_first_holds_the_directory(reference_orbit, tmp_path):
    """Two generators never interleave shards in one directory: the second one is refused by name,
    and the directory is writable again once the first is gone."""
    out = tmp_path / "ds"
    (out / "shards").mkdir(parents=True)
    # The first writer is another process holding the directory's lock (as a running generator does).
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, sys, time\n"
         f"fh = open({str(out / '.lock')!r}, 'a+')\n"
         "fcntl.lockf(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
         "fh.write('pid 12345\\n'); fh.flush()\n"
         "print('locked', flush=True)\n"
         "sys.stdin.read()\n"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RuntimeError, match=r"being written by pid 12345"):
            generate_dataset(orbit=reference_orbit, n_ics=1, seed=0, out=out, config=FAST, progress=False)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    assert not list((out / "shards").glob("ic_*.npz"))
    generate_dataset(orbit=reference_orbit, n_ics=1, seed=0, out=out, config=FAST, periods=1, n_zero=1, progress=False)
    assert len(list((out / "shards").glob("ic_*.npz"))) == 1


def test_manifest_from_before_a_new_mpc_setting_counts_as_the_same_run(tmp_path):
    """A manifest written before `fd_scheme` existed ran with its default (central), so
    resuming it with the default settings is allowed; another value is refused."""
    from expert.dataset_files import check_same_run as _check_same_run
    from expert.mpc import MPCConfig

    new = {"format": "x", "variant": "reference", "mpc": MPCConfig().to_dict(), "seed": 0}
    old_mpc = {k: v for k, v in new["mpc"].items() if k != "fd_scheme"}
    _check_same_run({**new, "mpc": old_mpc}, new, tmp_path)
    other = {**new, "mpc": MPCConfig(fd_scheme="forward").to_dict()}
    with pytest.raises(ValueError, match="different 'mpc'"):
        _check_same_run({**new, "mpc": old_mpc}, other, tmp_path)


# ------------------------------------------------- resume adopts only its own shards (issue 15) ----
class _Stop(Exception):
    pass


class _RecordingExecutor:
    """Records what a resume submits and stops it there (nothing is computed)."""

    def __init__(self):
        self.submitted = []

    def submit(self, fn, *args):
        self.submitted.append(args[4])  # run_initial_condition(orbit, config, x0, seed, ic_index, periods)
        raise _Stop


def _names(folder, pattern):
    return sorted(p.name for p in folder.glob(pattern))


def _strip_fingerprint(path):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "settings"}
    np.savez_compressed(path, **arrays)
    return arrays


def test_new_shards_carry_the_settings_fingerprint(made, reference_orbit):
    with np.load(made / "shards" / "ic_000000.npz") as z:
        settings = json.loads(str(z["settings"]))
    man = json.loads((made / "manifest.json").read_text())
    assert settings["mpc"] == FAST.to_dict() == man["mpc"] and settings["seed"] == 11 and settings["periods"] == 2
    assert settings["orbit"] == json.loads(json.dumps(reference_orbit.fingerprint()))
    assert settings["model"] == man["model"] and settings["variant"] == "reference"


def test_resume_without_manifest_and_other_settings_adopts_no_shard(made, reference_orbit, tmp_path, capsys):
    """The issue's case: delete manifest.json, rerun with other MPC settings: no old shard is adopted."""
    out = tmp_path / "other"
    shutil.copytree(made, out)
    (out / "manifest.json").unlink()
    other = MPCConfig(solver="sqp", major_iterations_limit=3, steps_per_period=10, major_feasibility_tolerance=0.05,
                      max_defect=0.05)
    ex = _RecordingExecutor()
    with pytest.raises(_Stop):
        generate_dataset(orbit=reference_orbit, out=out, config=other, executor=ex, **ARGS)
    assert ex.submitted == [0]  # the first run is computed anew
    assert _names(out / "shards", "ic_*.npz") == []
    assert _names(out / "shards", "*.foreign") == [f"ic_{i:06d}.npz.foreign" for i in range(3)]
    man = json.loads((out / "manifest.json").read_text())
    assert man["shards"] == {} and man["complete"] is False and man["mpc"] == other.to_dict()
    out_text, err = capsys.readouterr()
    assert out_text == ""  # warnings go to standard error only
    assert err.count("made with other settings (mpc differ)") == 3


def test_resume_without_manifest_and_the_same_settings_adopts_every_shard(made, reference_orbit, tmp_path):
    out = tmp_path / "same"
    shutil.copytree(made, out)
    (out / "manifest.json").unlink()
    ex = _RecordingExecutor()
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, executor=ex, **ARGS)
    assert ex.submitted == []
    _same(load_dataset(out, allow_incomplete=False), load_dataset(made))


def test_a_shard_without_fingerprint_is_adopted_only_when_a_manifest_lists_it(made, reference_orbit, tmp_path,
                                                                             capsys):
    out = tmp_path / "old"
    shutil.copytree(made, out)
    old = out / "shards" / "ic_000001.npz"
    _strip_fingerprint(old)  # a shard as written before fingerprints existed
    man = json.loads((out / "manifest.json").read_text())
    man["shards"][old.name]["sha256"] = hashlib.sha256(old.read_bytes()).hexdigest()
    (out / "manifest.json").write_text(json.dumps(man))
    # A valid manifest of this run vouches for it: adopted, nothing computed.
    ex = _RecordingExecutor()
    generate_dataset(orbit=reference_orbit, out=out, config=FAST, executor=ex, **ARGS)
    assert ex.submitted == [] and _names(out / "shards", "*.foreign") == []
    _same(load_dataset(out), load_dataset(made))
    # Without a manifest nothing vouches for it: set aside and recomputed; the fingerprinted ones stay.
    (out / "manifest.json").unlink()
    with pytest.raises(_Stop):
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, executor=ex, **ARGS)
    assert ex.submitted == [1]
    assert _names(out / "shards", "ic_*.npz") == ["ic_000000.npz", "ic_000002.npz"]
    assert _names(out / "shards", "*.foreign") == ["ic_000001.npz.foreign"]
    assert "carries no settings fingerprint" in capsys.readouterr().err


def test_a_listed_shard_of_other_settings_is_refused_on_load(made, reference_orbit, tmp_path):
    out = tmp_path / "mixed"
    shutil.copytree(made, out)
    path = out / "shards" / "ic_000000.npz"
    arrays = _strip_fingerprint(path)
    settings = json.loads(str(np.load(made / "shards" / "ic_000000.npz")["settings"]))
    np.savez_compressed(path, **arrays, settings=np.array(json.dumps(dict(settings, seed=99))))
    man = json.loads((out / "manifest.json").read_text())
    man["shards"][path.name]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (out / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match=r"ic_000000.npz does not belong to its manifest: .*\(seed differ\)"):
        load_dataset(out)


@pytest.mark.parametrize("content, message", [
    (lambda text: text[: len(text) // 2], "is truncated or corrupt (invalid JSON at character"),
    (lambda text: "null", "does not hold a JSON object (it holds NoneType null)"),
    (lambda text: json.dumps(dict(json.loads(text), shards=list(json.loads(text)["shards"]))),
     "'shards' must be a JSON object, got list"),
    (lambda text: json.dumps(dict(json.loads(text), shards={"ic_000000.npz": None})), "shard entry 'ic_000000.npz'"),
])  # fmt: skip
def test_a_broken_manifest_is_refused_with_how_to_recover(made, reference_orbit, tmp_path, capsys, content, message):
    from fwuav_drake.cli import main

    out = tmp_path / "broken"
    shutil.copytree(made, out)
    man = out / "manifest.json"
    man.write_text(content(man.read_text()))
    for call in (lambda: load_dataset(out),
                 lambda: generate_dataset(orbit=reference_orbit, out=out, config=FAST, executor=_RecordingExecutor(),
                                          **ARGS)):  # fmt: skip
        with pytest.raises(ValueError) as err:
            call()
        assert message in str(err.value) and "move it aside and rerun the same" in str(err.value)
    assert main(["expert", "info", str(out)]) == 2
    out_text, err_text = capsys.readouterr()
    assert out_text == "" and err_text.count("\n") == 1 and message in err_text


def test_the_committed_data_sets_still_load_and_resume(tmp_path):
    """Shards written before fingerprints existed: a valid manifest vouches for them."""
    from expert.mpc import MPCConfig as Config
    from fwuav_drake.orbit import default_orbit, shipped_orbit

    root = os.path.join(os.path.dirname(__file__), "..", "data", "expert")
    for folder, orbit_name in (("consistent", "consistent"), ("reference-verbatim-orbit", "reference-verbatim")):
        orbit = shipped_orbit(orbit_name)
        ds = load_dataset(os.path.join(root, folder), orbit=orbit, variant=orbit.variant, allow_incomplete=False)
        assert ds.n_pairs == 1287 + 300
    out = tmp_path / "consistent"
    shutil.copytree(os.path.join(root, "consistent"), out)
    m = json.loads((out / "manifest.json").read_text())
    ex = _RecordingExecutor()
    generate_dataset(orbit=default_orbit("consistent"), out=out, config=Config(**m["mpc"]), n_ics=m["n_ics"],
                     seed=m["seed"], periods=m["periods"], target_pairs=m["target_pairs"], n_zero=m["n_zero_pairs"],
                     executor=ex, progress=False)
    assert ex.submitted == [] and not _names(out / "shards", "*.foreign")
    assert json.loads((out / "manifest.json").read_text())["shards"] == m["shards"]


# ------------------------------------------------------------------------ the writer lock ----
def test_a_symlinked_lock_is_refused_and_its_target_untouched(reference_orbit, tmp_path, capsys):
    from fwuav_drake.cli import main

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "prepared"
    out.mkdir()
    (out / ".lock").symlink_to(victim)
    with pytest.raises(RuntimeError, match=r"its lock file .*\.lock is a symbolic link"):
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, executor=_RecordingExecutor(), **ARGS)
    assert main(["expert", "dataset", "--variant", "reference", "--n-ics", "1", "--seed", "0", "--out", str(out),
                 "--no-progress"]) == 2
    assert "is a symbolic link" in capsys.readouterr().err
    assert victim.read_text() == "precious\n" and (out / ".lock").is_symlink()
    assert not (out / "manifest.json").exists()
    # a hard link to another file is refused the same way
    (out / ".lock").unlink()
    os.link(victim, out / ".lock")
    with pytest.raises(RuntimeError, match="other hard links"):
        generate_dataset(orbit=reference_orbit, out=out, config=FAST, executor=_RecordingExecutor(), **ARGS)
    assert victim.read_text() == "precious\n"


def test_atomic_writes_replace_a_link_instead_of_writing_through_it(tmp_path):
    from fwuav_drake.fileio import atomic_write_text

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    link = tmp_path / "manifest.json"
    link.symlink_to(victim)
    atomic_write_text(link, "new\n")
    assert victim.read_text() == "precious\n"
    assert not link.is_symlink() and link.read_text() == "new\n"


# ------------------------------------------------------------------ no orphans, no tracebacks ----
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process table through psutil on Linux")
def test_pool_workers_end_when_the_generator_is_killed(tmp_path):
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "orphans"
    cmd = [sys.executable, "-m", "fwuav_drake.cli", "expert", "dataset", "--variant", "reference", "--n-ics", "2",
           "--seed", "1", "--out", str(out), "--workers", "1", "--periods", "1", "--n-zero", "0", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    workers = []
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 120
        while not workers and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
            workers = parent.children()  # the pool's worker, busy with a full-size MPC run (tens of seconds)
        assert workers, "the generator started no worker"
        os.kill(proc.pid, signal.SIGKILL)  # the parent only: its worker must notice by itself
        proc.wait()
        gone, alive = psutil.wait_procs(workers, timeout=10)
        assert alive == [], f"workers {[p.pid for p in alive]} outlived their parent"
    finally:
        for p in workers:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.kill()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_scheduler_without_distributed_fails_in_one_line(reference_orbit, tmp_path, monkeypatch, capsys):
    from fwuav_drake.cli import main

    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` raises ImportError
    rc = main(["expert", "dataset", "--variant", "reference", "--n-ics", "1", "--seed", "0", "--out",
               str(tmp_path / "ds"), "--scheduler", "tcp://127.0.0.1:1", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and err.count("\n") == 1
    assert "needs the 'distributed' package" in err and "pip install 'dask[distributed]'" in err
    assert not (tmp_path / "ds").exists()


def test_sampling_within_an_initial_error_keeps_the_draw_order(reference_orbit):
    from fwuav_drake.tracking import weighted_error_norm

    pv = np.asarray(reference_orbit.scales)
    every = sample_initial_conditions(reference_orbit, 400, 3)
    err = weighted_error_norm(every, reference_orbit.X0, pv)
    inside = sample_initial_conditions(reference_orbit, 40, 3, max_initial_error=1.0)
    assert np.all(weighted_error_norm(inside, reference_orbit.X0, pv) < 1.0)
    # the kept draws are the unfiltered stream's draws below the limit, in order (independent truth:
    # the unfiltered sampler, filtered here); the first rejection chunk (256 draws) holds more than 40
    np.testing.assert_array_equal(inside, every[:256][err[:256] < 1.0][:40])
    np.testing.assert_array_equal(sample_initial_conditions(reference_orbit, 10, 3, max_initial_error=1.0), inside[:10])
    with pytest.raises(ValueError, match=r"^max_initial_error must be a number > 0, got 0.0$"):
        sample_initial_conditions(reference_orbit, 4, 3, max_initial_error=0.0)
    with pytest.raises(ValueError, match=r"^max_initial_error must be a finite number, got nan$"):
        sample_initial_conditions(reference_orbit, 4, 3, max_initial_error=float("nan"))
