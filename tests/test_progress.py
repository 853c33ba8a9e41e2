"""Progress output: a tqdm bar on a terminal, whole lines when standard error is redirected."""
import io

from fwuav_drake.machine import available_cpus, processor_info
from fwuav_drake.progress import LineProgress, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_redirected_progress_prints_a_line_per_ten_percent_without_carriage_returns():
    out = io.StringIO()
    bar = progress_bar(total=300, desc="evaluate", unit="run-period", stream=out, unit_scale=True)
    assert isinstance(bar, LineProgress)
    for _ in range(30):
        bar.update(10)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert [ln.split(":")[1].split("%")[0].strip() for ln in lines[:-1]] == [str(p) for p in range(10, 100, 10)]
    assert lines[-1].startswith("evaluate: done 300/300 run-period")


def test_redirected_progress_over_an_iterable_reports_each_step_and_the_postfix():
    out = io.StringIO()
    seen = []
    bar = progress_bar(range(3, 5), total=4, initial=2, desc="dagger", unit="iter", stream=out)
    for it in bar:
        seen.append(it)
        bar.set_postfix(n=10 * it)
    bar.close()
    assert seen == [3, 4]
    first, last = out.getvalue().splitlines()
    assert first.startswith("dagger: 75% (3/4 iter)") and first.endswith("[n=30]")
    assert last.startswith("dagger: done 4/4 iter in ") and last.endswith("[n=40]")


def test_terminal_gets_tqdm_and_disabled_progress_prints_nothing():
    from tqdm import tqdm

    bar = progress_bar(total=5, desc="x", stream=_Terminal())
    assert isinstance(bar, tqdm)
    bar.close()
    out = io.StringIO()
    silent = progress_bar([1, 2], total=2, desc="x", enabled=False, stream=out)
    assert list(silent) == [1, 2]
    silent.update(1)
    silent.close()
    assert out.getvalue() == ""


def test_processor_info_names_a_model_and_vector_flags_from_cpuinfo():
    info = processor_info()
    assert set(info) == {"model", "vector_extensions"}
    try:
        cpuinfo = open("/proc/cpuinfo").read()
    except OSError:
        return
    flags = next((ln.split(":", 1)[1].split() for ln in cpuinfo.splitlines() if ln.startswith(("flags", "Features"))), [])
    assert info["vector_extensions"] == sorted({f for f in flags if f.startswith(("sse", "ssse", "avx", "fma", "amx", "f16c", "neon", "asimd", "sve"))})
    if "avx2" in flags:
        assert "avx2" in info["vector_extensions"]
    assert 1 <= available_cpus()


def test_pipeline_command_uses_every_cpu_and_reports_its_wall_and_cpu_time(monkeypatch, capsys):
    import json

    import learn.pipeline
    from fwuav_drake.cli import build_parser
    from learn.commands.pipeline import config_from_args, run_pipeline_command

    parser = build_parser()
    assert config_from_args(parser.parse_args(["pipeline", "--quick"])).workers == available_cpus()
    assert config_from_args(parser.parse_args(["pipeline", "--tiny"])).workers == 1
    assert config_from_args(parser.parse_args(["pipeline", "--quick", "--workers", "3"])).workers == 3

    def fake_run(config, workdir, progress=True, scheduler=None):
        import time

        start = time.process_time()
        while time.process_time() - start < 0.3:  # CPU time, whatever the load (a fixed loop may be rounded to 0.0 s)
            sum(i * i for i in range(10_000))
        return {"stages": []}

    monkeypatch.setattr(learn.pipeline, "run_pipeline", fake_run)
    assert run_pipeline_command(parser.parse_args(["pipeline", "--quick", "--workdir", "unused"])) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["wall_s"] > 0 and summary["cpu_s"] > 0  # the fake run spends CPU time
    last = err.strip().splitlines()[-1]
    assert last.startswith("fwuav pipeline: ") and " wall, " in last and "s CPU (this process and its workers)" in last
