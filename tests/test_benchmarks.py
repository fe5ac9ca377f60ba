"""The benchmark scripts write the tables the speed page includes (never a hand copy).

The quick scripts run here at tiny sizes into a temporary folder (their figures are not
checked: a wall-clock bound has no place in a test); the checked-in result files are checked
against the scripts that write them and the page that includes them.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from benchmarks import qp_solvers, report, scenarios, single_env, torchrl_env

ROOT = Path(__file__).resolve().parents[1]
SPEED_PAGE = ROOT / "docs" / "guide" / "speed.md"
PUBLISHED = re.compile(r'publish\(\s*"([a-z_]+)"')


def _published_names() -> dict[str, str]:
    """{results name: script} for every benchmark script that publishes a table."""
    names = {}
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        for name in PUBLISHED.findall(script.read_text()):
            names[name] = script.stem
    return names


def _table_rows(text: str) -> list[list[str]]:
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not set(line) <= set("|-: "):
            rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_every_benchmark_publishes_under_its_own_name():
    names = _published_names()
    # each script writes the file named after itself (so the page's include names the script)
    assert names and all(name == script for name, script in names.items()), names
    # the scripts that measure speed all publish (sac_vs_ppo measures learning, not speed;
    # report and timing are their helpers)
    helpers = {"__init__", "report", "timing"}
    scripts = {p.stem for p in (ROOT / "benchmarks").glob("*.py")} - helpers
    assert scripts - set(names) == {"sac_vs_ppo"}


def test_every_result_file_is_written_by_a_script_and_included_on_the_speed_page():
    names = set(_published_names())
    files = {p.stem for p in (ROOT / "benchmarks" / "results").glob("*.md")}
    assert files <= names, f"result files no script writes: {sorted(files - names)}"
    page = SPEED_PAGE.read_text()
    included = set(re.findall(r'--8<-- "benchmarks/results/([a-z_]+)\.md"', page))
    assert included == files, (
        f"on the page but no file: {sorted(included - files)}; "
        f"a file the page leaves out: {sorted(files - included)}"
    )
    for name in files:
        text = (ROOT / "benchmarks" / "results" / f"{name}.md").read_text()
        first = text.splitlines()[0]
        assert first.startswith(f"<!-- python -m benchmarks.{name}"), (name, first)
        assert "logical CPUs" in text, f"{name}.md does not name its machine"
        assert _table_rows(text), f"{name}.md holds no table"


def test_publish_writes_the_command_and_the_machine(tmp_path, capsys):
    out = tmp_path / "sub" / "x.md"
    text = report.publish("x", "| a | b |\n|---|---|\n| 1 | 2 |\n", out, ["--seconds", "0.1"])
    assert out.read_text() == text
    assert text.startswith("<!-- python -m benchmarks.x --seconds 0.1 -->\n| a | b |")
    assert "logical CPUs" in text and "Python " in text and "numpy " in text
    assert text in capsys.readouterr().out


def test_publish_rejects_a_string_path(tmp_path):
    with pytest.raises(TypeError, match=r"pathlib\.Path"):
        report.publish("x", "| a |", str(tmp_path / "x.md"))


def test_every_script_defaults_to_its_results_file():
    assert report.default_out("scenarios") == ROOT / "benchmarks" / "results" / "scenarios.md"


def _numbers(cell: str) -> float:
    return float(cell.replace(",", "").rstrip("x"))


def test_qp_solvers_runs_and_writes(tmp_path):
    out = tmp_path / "qp.md"
    qp_solvers.main(["--batch", "8", "--seconds", "0.01", "--out", str(out)])
    rows = _table_rows(out.read_text())
    header, body = rows[0], rows[1:]
    assert header[2] == "solver"
    assert {r[2] for r in body} >= {"piqp (single)", "exact (single)", "scipy nnls (single)"}
    # the reference's own ratio is exactly one, every figure positive and finite
    assert all(_numbers(r[5]) == 1.0 for r in body if r[2] == "scipy nnls (single)")
    assert all(math.isfinite(_numbers(r[3])) and _numbers(r[3]) > 0 for r in body)


def test_single_env_runs_and_writes(tmp_path):
    out = tmp_path / "single.md"
    single_env.main(["--seconds", "0.02", "--repeats", "1", "--out", str(out)])
    text = out.read_text()
    assert re.search(r"CoTransport-v1 / Pendulum-v1 = \d+\.\d{3}", text)
    names = [r[0] for r in _table_rows(text)]
    assert "Pendulum-v1" in names and any("step_zoh" in n for n in names)


def test_scenarios_runs_and_writes(tmp_path):
    out = tmp_path / "scen.md"
    scenarios.main(
        ["--seconds", "0.02", "--repeats", "1", "--ks", "1", "4", "--scenarios", "delayed",
         "--out", str(out)]
    )  # fmt: skip
    body = _table_rows(out.read_text())[1:]
    # nominal is added as the reference of the ratios; its numba row is 1.000x at every K
    assert [(r[0], r[1]) for r in body] == [
        ("nominal", "numba"), ("nominal", "numpy"), ("delayed", "numba"), ("delayed", "numpy")
    ]  # fmt: skip
    assert body[0][3] == "1.000x" and body[0][5] == "1.000x"


def test_torchrl_env_runs_and_writes(tmp_path):
    out = tmp_path / "trl.md"
    torchrl_env.main(["--seconds", "0.02", "--repeats", "1", "--sizes", "4", "--out", str(out)])
    body = _table_rows(out.read_text())[1:]
    assert {r[0] for r in body} == set(torchrl_env.ENVS)
    assert [r[3] for r in body if r[0] == "CoTransportVectorEnv"] == ["1.00x"]


def test_the_timing_loop_counts_the_calls_after_the_warm_up():
    """``timing.rate`` is the calls after the warm-up times the batch over the time they took:
    counted here by the step itself, with a fake clock that advances one second a read."""
    from unittest import mock

    from benchmarks import timing

    for chunk in (1, 4):
        calls = []
        clock = map(float, range(100))
        with mock.patch.object(timing.time, "perf_counter", side_effect=clock):
            got = timing.rate(calls.append, batch=3, seconds=2.0, chunk=chunk)
        # clock: 0 at the start, 1 after the first chunk, 2 after the second (>= 2 s: stop)
        assert calls == [0, *range(2 * chunk)]
        assert got == 2 * chunk * 3 / 2.0
    with pytest.raises(ValueError, match="chunk"):
        timing.rate(calls.append, 1, 1.0, chunk=0)
