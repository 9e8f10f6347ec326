"""The koopman-place command line: reproduce, table, figures, profiles."""

import csv
import io
import os
import subprocess
import sys

import pytest

from koopman_place import cli
from koopman_place.experiments import tables as tables_mod

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_parser_defaults_and_aliases():
    args = cli.build_parser().parse_args(["reproduce", "--methods", "ours", "SL",
                                          "--targets", "0.96:0.2", "--set", "max_epochs=7"])
    assert args.profile == "paper" and args.engine == "local"
    assert args.methods == ["koopman", "sl"]
    assert args.targets == [(0.96, 0.2)] and args.settings == [("max_epochs", 7)]
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["reproduce", "--targets", "0.96"])
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["reproduce", "--methods", "lqr"])
    # Every built-in plant, the multi profile's two-input one too.
    args = cli.build_parser().parse_args(["reproduce", "--profile", "multi",
                                          "--systems", "coupled_oscillators"])
    assert args.systems == ["coupled_oscillators"]
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["reproduce", "--systems", "pendulum"])


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("cli") / "res")
    code = cli.main(["reproduce", "--profile", "smoke", "--systems", "duffing", "--methods",
                     "ours", "sl", "--targets", "1:0.1", "0.92:0.2", "--out", out,
                     "--workers", "1", "--quiet", "--no-figures"])
    assert code == 0
    return out


def test_reproduce_writes_results_and_report(results, capsys):
    assert len(os.listdir(os.path.join(results, "runs"))) == 2 * 2 * 2
    assert os.path.exists(os.path.join(results, "table.md"))
    text = open(os.path.join(results, "RESULTS.md")).read()
    assert "koopman-place reproduce --profile smoke" in text and "(a) Duffing" in text


def test_table_formats(results, capsys, tmp_path):
    assert cli.main(["table", results]) == 0
    md = capsys.readouterr().out
    assert "(a) Duffing" in md and "| 0.92 | 0.2 |" in md and "## Summary" in md
    assert cli.main(["table", results, "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert {r["method"] for r in rows} == set(tables_mod.METHOD_ORDER)   # LIN column too
    out = tmp_path / "t.tex"
    md_path = tmp_path / "RESULTS.md"
    assert cli.main(["table", results, "--format", "latex", "--out", str(out),
                     "--results-md", str(md_path)]) == 0
    assert "\\toprule" in out.read_text()
    assert f"--results-md {md_path}" in md_path.read_text()
    assert cli.main(["table", str(tmp_path / "missing")]) == 2


def test_figures(results, tmp_path):
    folder = str(tmp_path / "figs")
    assert cli.main(["figures", results, "--out", folder]) == 0
    for name in ("figure2.png", "figure2.pdf", "figure3.png", "figure3.pdf"):
        assert os.path.getsize(os.path.join(folder, name)) > 1000


def test_python_m_entry_point():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-m", "koopman_place", "profiles"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "quick:" in done.stdout and "paper:" in done.stdout
