"""Every example script runs headless on the small budget and writes its three figures."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
FIGURES = ("pzmap", "rlocus", "response")

# Every example runs in the default suite (about 10 s each on the small budget).
CASES = [pytest.param(name, id=name)
         for name in ("vanderpol", "fitzhugh_nagumo", "duffing", "rossler", "pendulum",
                      "coupled_oscillators")]


def test_every_example_is_tested():
    scripts = {p.stem for p in EXAMPLES.glob("*.py") if not p.stem.startswith("_")}
    assert scripts == {c.values[0] for c in CASES}


@pytest.mark.parametrize("name", CASES)
def test_example_runs_and_saves_figures(name, tmp_path):
    env = dict(os.environ, KOOPMAN_PLACE_EXAMPLE_BUDGET="small", SHOW="0", MPLBACKEND="Agg",
               KOOPMAN_PLACE_EXAMPLE_OUT=str(tmp_path),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py")], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "designed eig(A - B F)" in proc.stdout
    assert "eigenvalue error (MAE, 50 runs)" in proc.stdout
    for fig in FIGURES:
        png = tmp_path / f"{name}_{fig}.png"
        assert png.is_file(), f"{png.name} was not written"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_unknown_budget_is_refused(tmp_path):
    env = dict(os.environ, KOOPMAN_PLACE_EXAMPLE_BUDGET="huge", SHOW="0",
               KOOPMAN_PLACE_EXAMPLE_OUT=str(tmp_path),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(EXAMPLES / "vanderpol.py")], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "KOOPMAN_PLACE_EXAMPLE_BUDGET" in proc.stderr
