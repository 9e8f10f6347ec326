"""The experiment sweep: run ids, task units, atomic results, resume, failures, kill, Dask."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from koopman_place import experiments as sweep
from koopman_place.experiments import store as sweep_store
from koopman_place.experiments import (PROFILES, Profile, clean_stale_temp_files, plan_runs, plan_units,
                                 read_records, run_config, run_id, run_sweep, write_atomic)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Tiny budgets: every method in well under a second per unit.
TINY = PROFILES["smoke"]
TWO_TARGETS = [(1.0, 0.1), (0.96, 0.2)]


def _maes(out):
    return {r["id"]: r["mae_runs"] for r in read_records(out) if r["status"] == "ok"}


# ------------------------------------------------------------ planning

def test_run_id_is_deterministic_and_covers_the_options():
    cfg = run_config("vanderpol", (1.0, 0.1), "koopman", 3, "quick")
    assert run_id(cfg) == run_id(run_config("vanderpol", (1.0, 0.1), "koopman", 3, "quick"))
    assert run_id(cfg).startswith("vanderpol-koopman-r1.00-a0.10-s3-")
    renamed = Profile("other", n_seeds=1, options=dict(PROFILES["quick"].options))
    assert run_id(run_config("vanderpol", (1.0, 0.1), "koopman", 3, renamed)) == run_id(cfg)
    changed = PROFILES["quick"].replace(options={"max_epochs": 999})
    assert run_id(run_config("vanderpol", (1.0, 0.1), "koopman", 3, changed)) != run_id(cfg)
    assert run_id(run_config("vanderpol", (1.0, 0.1), "koopman", 4, "quick")) != run_id(cfg)
    assert cfg["evaluation"] == {"n_runs": 50, "seed": 10_003}
    assert cfg["options"]["max_epochs"] == 600 and "progress" not in cfg["options"]


def test_paper_profile_is_the_design_defaults():
    from koopman_place import DesignOptions
    p = PROFILES["paper"]
    assert p.n_seeds == 10 and p.n_eval_runs == 50
    assert p.design_options() == DesignOptions()


def test_eval_seed_pairs_methods_and_targets():
    runs = plan_runs("smoke", systems=["duffing"])
    by_seed = {}
    for r in runs:
        by_seed.setdefault(r.seed, set()).add(r.eval_seed)
    assert by_seed == {0: {10_000}, 1: {10_001}}


def test_units_group_methods_and_put_the_largest_first():
    runs = plan_runs("quick")
    assert len(runs) == 4 * 6 * 7 * 5
    units = plan_units(runs, seeds_per_unit=5)
    assert len(units) == 4 * 4
    assert sorted({u.methods for u in units}) == [("rl",), ("rl-pathwise",), ("sl", "linearize"),
                                                  ("sn", "koopman", "pathwise")]
    costs = [u.cost for u in units]
    assert costs == sorted(costs, reverse=True)
    assert units[0].system == "rossler"
    for u in units:
        assert len(u.runs) == 6 * 5 * len(u.methods)
        assert {r.system for r in u.runs} == {u.system}
    # Smaller chunks split the seeds, never the targets.
    units = plan_units(runs, seeds_per_unit=2)
    assert {len(u.seeds) for u in units} == {1, 2}


def test_profile_rejects_unknown_options():
    with pytest.raises(TypeError):
        PROFILES["quick"].replace(options={"max_epoch": 3})
    with pytest.raises(ValueError):
        sweep.get_profile("nope")


# ------------------------------------------------------------ storage

def test_write_atomic_leaves_no_temp_file(tmp_path):
    path = tmp_path / "a.json"
    write_atomic(str(path), '{"x": 1}')
    write_atomic(str(path), b'{"x": 2}')
    assert json.loads(path.read_text()) == {"x": 2}
    assert os.listdir(tmp_path) == ["a.json"]


def test_stale_temp_files_are_ignored_and_cleaned(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    host = sweep_store._host_tag()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    stale = runs / f".tmp.{dead}.{host}.abc.part"
    live = runs / f".tmp.{os.getpid()}.{host}.def.part"
    stale.write_text('{"id": "half-writ')
    live.write_text('{"id": "being written')
    (runs / "x.json").write_text(json.dumps({"id": "x", "status": "ok", "system": "vanderpol",
                                             "method": "sl", "seed": 0, "mae": 0.1,
                                             "target": {"abs": 1.0, "arg": 0.1}}))
    assert [r["id"] for r in read_records(str(tmp_path))] == ["x"]
    assert clean_stale_temp_files(str(tmp_path)) == 1
    assert not stale.exists() and live.exists()


# ------------------------------------------------------------ sweeps

def test_small_sweep_stores_everything_and_resumes(tmp_path):
    out = str(tmp_path / "res")
    rep = run_sweep(out, TINY, systems=["vanderpol"], methods=["sl", "sn", "koopman"],
                    targets=TWO_TARGETS, workers=1, progress=False, log=False)
    assert (rep.n_planned, rep.n_ok, rep.n_failed, rep.n_skipped) == (12, 12, 0, 0)
    recs = read_records(out)
    assert len(recs) == 12 and all(r["status"] == "ok" for r in recs)
    r = next(r for r in recs if r["method"] == "koopman" and r["seed"] == 0)
    assert len(r["mae_runs"]) == TINY.n_eval_runs
    assert r["mae"] == pytest.approx(np.mean(r["mae_runs"]))
    assert r["sn_fit_reused"] is True
    assert r["training"]["stop_reason"] in ("patience", "max_epochs")
    assert "validation_curve" in r["training"] and "stop_epoch" in r["training"]
    # The best validation error of each of its side-by-side starts (D23), and its restarts;
    # the kept start is the one of lowest error.
    starts = r["training"]["starts"]
    assert len(starts) == 2 and r["training"]["restarts"] in (0, 1)
    if r["training"]["restarts"] == 0:
        assert min(starts.values()) == r["training"]["best_validation_error"]
        assert r["init"] == min(starts, key=starts.get)
    assert set(r["versions"]) >= {"python", "torch", "casadi", "numpy", "koopman_place"}
    assert r["git_commit"]
    assert r["config"]["evaluation"]["seed"] == 10_000
    # Seed 0 controllers are stored, and every record names an existing one.
    ctrl_files = os.listdir(os.path.join(out, "controllers"))
    assert len(ctrl_files) == 3 * 2
    for rec in recs:
        if rec["seed"] == 0:
            assert os.path.exists(os.path.join(out, rec["controller"]))
    manifest = sweep.read_manifest(out)
    assert manifest["profile"] == "smoke" and manifest["sessions"][-1]["status"] == "complete"
    with open(os.path.join(out, "sweep.log")) as fh:
        assert len(fh.readlines()) == 12
    # Rerun: nothing to do; files untouched.
    mtimes = {f: os.path.getmtime(os.path.join(out, "runs", f))
              for f in os.listdir(os.path.join(out, "runs"))}
    rep2 = run_sweep(out, TINY, systems=["vanderpol"], methods=["sl", "sn", "koopman"],
                     targets=TWO_TARGETS, workers=1, progress=False, log=False)
    assert (rep2.n_skipped, rep2.n_ok) == (12, 0)
    assert mtimes == {f: os.path.getmtime(os.path.join(out, "runs", f))
                      for f in os.listdir(os.path.join(out, "runs"))}


def test_koopman_alone_equals_koopman_after_sn(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    run_sweep(a, TINY, systems=["vanderpol"], methods=["sn", "koopman"], targets=TWO_TARGETS,
              workers=1, progress=False, log=False)
    run_sweep(b, TINY, systems=["vanderpol"], methods=["koopman"], targets=TWO_TARGETS,
              seeds_per_unit=1, workers=1, progress=False, log=False)
    ma, mb = _maes(a), _maes(b)
    assert set(mb) <= set(ma)
    assert all(ma[k] == mb[k] for k in mb)
    # The records carry the design-time check and flags (D24).
    for r in read_records(b):
        assert r["check_error"] > 0 and r["flags"][:1] == ([r["flag"]] if r["flag"] else [])


def test_failed_runs_are_recorded_and_retried_on_request(tmp_path, monkeypatch):
    import koopman_place.design as design
    real = design.design_many

    def flaky(system, jobs, method="koopman", **kw):
        if method == "sl":
            raise RuntimeError("injected failure")
        return real(system, jobs, method, **kw)

    monkeypatch.setattr(design, "design_many", flaky)
    out = str(tmp_path / "res")
    kw = dict(systems=["duffing"], methods=["sl", "rl"], targets=TWO_TARGETS[:1], workers=1,
              progress=False, log=False)
    rep = run_sweep(out, TINY, **kw)
    assert (rep.n_ok, rep.n_failed) == (2, 2)
    failed = [r for r in read_records(out) if r["status"] == "failed"]
    assert len(failed) == 2 and all(r["method"] == "sl" for r in failed)
    assert "injected failure" in failed[0]["traceback"] and failed[0]["stage"] == "design"
    assert run_sweep(out, TINY, **kw).n_skipped == 4            # not retried by default
    monkeypatch.setattr(design, "design_many", real)
    rep = run_sweep(out, TINY, retry_failed=True, **kw)
    assert (rep.n_ok, rep.n_failed, rep.n_skipped) == (2, 0, 2)
    assert all(r["status"] == "ok" for r in read_records(out))


def test_interrupted_training_is_never_stored(tmp_path, monkeypatch):
    import koopman_place.design as design
    real = design.design_many

    def interrupted(system, jobs, method="koopman", **kw):
        ctrls = real(system, jobs, method, **kw)
        if method == "rl":           # as the engine reports Ctrl-C during training
            ctrls[-1].info["stop_reason"] = "interrupted"
        return ctrls

    monkeypatch.setattr(design, "design_many", interrupted)
    out = str(tmp_path / "res")
    with pytest.raises(KeyboardInterrupt):
        run_sweep(out, TINY, systems=["vanderpol"], methods=["sl", "rl"], targets=TWO_TARGETS,
                  workers=1, progress=False, log=False)
    assert {r["method"] for r in read_records(out)} <= {"sl"}
    assert sweep.read_manifest(out)["sessions"][-1]["status"] == "interrupted"


# The kill tests: 1 system, 2 targets, sl + sn + koopman, 4 seeds of one unit each. Units
# run largest first, so the first result files are SN runs, written while the other
# worker is still training; koopman and the other units keep the sweep busy for a second or
# more after them, so the signal lands mid-way.
KILL_PROFILE = TINY.replace(n_seeds=4, seeds_per_unit=1,
                            options={"n_sequences": 10, "T": 100, "max_epochs": 40,
                                     "patience": 40, "eval_every": 10})
KILL_SWEEP = dict(systems=["vanderpol"], methods=["sl", "sn", "koopman"],
                  targets=[(1.0, 0.1), (0.92, 0.2)])
KILL_TOTAL = 2 * 3 * 4


def _cli(out, *extra):
    return [sys.executable, "-m", "koopman_place", "reproduce", "--profile", "smoke",
            "--systems", "vanderpol", "--methods", "sl", "sn", "ours",
            "--targets", "1:0.1", "0.92:0.2", "--seeds", "4", "--seeds-per-unit", "1",
            "--set", "n_sequences=10", "--set", "T=100", "--set", "max_epochs=40",
            "--set", "patience=40", "--set", "eval_every=10", "--out", out, "--no-figures",
            "--no-report", "--quiet", *extra]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _interrupt(cmd, out, sig, group):
    """Start the CLI, wait for its first result file, send `sig`; return its exit status."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    runs = os.path.join(out, "runs")
    deadline = time.time() + 120
    try:
        while proc.poll() is None and deadline > time.time():   # a timeout, not a timing assertion
            if os.path.isdir(runs) and any(n.endswith(".json") for n in os.listdir(runs)):
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the sweep finished before it could be interrupted: " \
                                    + proc.stderr.read().decode()[-2000:]
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        proc.wait(timeout=60)
        # The pool workers of the group die (and are reaped) a moment after the parent.
        while deadline > time.time():
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        err = proc.stderr.read().decode()
        proc.stderr.close()
    return proc.returncode, err


def _check_files(out):
    for name in os.listdir(os.path.join(out, "runs")):
        if name.endswith(".json"):
            with open(os.path.join(out, "runs", name)) as fh:
                assert json.load(fh)["id"] == name[:-5]


def test_resume_after_kill_gives_the_uninterrupted_table(tmp_path):
    """SIGKILL a real sweep (its process group: parent and pool workers) mid-way, resume it."""
    from koopman_place.experiments import tables
    out = str(tmp_path / "killed")
    code, err = _interrupt(_cli(out, "--workers", "2"), out, signal.SIGKILL, group=True)
    assert code == -signal.SIGKILL, err[-3000:]
    n_done = len(read_records(out))
    assert 1 <= n_done < KILL_TOTAL
    _check_files(out)
    rep = run_sweep(out, KILL_PROFILE, workers=1, progress=False, log=False, **KILL_SWEEP)
    assert rep.n_skipped == n_done and rep.n_ok == KILL_TOTAL - n_done and rep.complete
    assert not [n for n in os.listdir(os.path.join(out, "runs")) if not n.endswith(".json")]
    # Uninterrupted reference, grouped differently (all seeds in one unit).
    ref = str(tmp_path / "ref")
    run_sweep(ref, KILL_PROFILE, workers=1, seeds_per_unit=4, progress=False, log=False,
              **KILL_SWEEP)
    assert _maes(out) == _maes(ref) and len(_maes(ref)) == KILL_TOTAL
    rows_a = tables.table_rows(read_records(out))
    rows_b = tables.table_rows(read_records(ref))
    for fmt in ("markdown", "csv", "latex"):
        assert tables.format_table(rows_a, fmt) == tables.format_table(rows_b, fmt)


def test_sigterm_stops_the_sweep_cleanly(tmp_path):
    out = str(tmp_path / "terminated")
    code, err = _interrupt(_cli(out, "--workers", "1"), out, signal.SIGTERM, group=False)
    assert code == 130, err[-3000:]
    n_done = len(read_records(out))
    assert 1 <= n_done < KILL_TOTAL, err[-3000:]
    _check_files(out)
    session = sweep.read_manifest(out)["sessions"][-1]
    assert session["status"] == "interrupted" and session["n_ok"] == n_done, (session, err)


def test_dask_local_cluster_gives_the_local_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    kw = dict(systems=["fitzhugh_nagumo"], methods=["sl", "rl"], targets=TWO_TARGETS,
              progress=False, log=False)
    local = str(tmp_path / "local")
    run_sweep(local, TINY, workers=1, **kw)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        shared = str(tmp_path / "dask")
        rep = run_sweep(shared, TINY, engine="dask", address=cluster.scheduler_address, **kw)
        assert (rep.n_ok, rep.n_lost) == (8, 0)
        # Workers without access to the folder: results travel back with each unit.
        sent = str(tmp_path / "dask_sent")
        rep = run_sweep(sent, TINY, engine="dask", address=cluster.scheduler_address,
                        shared_dir=False, **kw)
        assert rep.n_ok == 8
    assert _maes(local) == _maes(shared) == _maes(sent)
    assert len(os.listdir(os.path.join(sent, "controllers"))) == 2 * 2
