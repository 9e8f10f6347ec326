"""The sweep driver: :func:`run_sweep` plans, schedules and resumes a sweep."""

import os
import socket
import time
import warnings



from .._validation import as_positive_int, as_seed
from .profiles import _CONTROLLERS, _RUNS, get_profile
from .planning import plan_runs, plan_units
from .store import _host_tag, claim_run, clean_stale_temp_files, release_claim
from .provenance import _loadavg, _now, environment_info
from .worker import _store, run_unit
from .progress import SweepReport, _Progress, _stored_status, _update_manifest
from .executors import _DaskEngine, _InProcess, _LokyEngine

__all__ = ['run_sweep']


def run_sweep(out, profile="paper", *, systems=None, methods=None, targets=None, n_seeds=None,
              options=None, n_eval_runs=None, seeds_per_unit=None, engine="local", address=None,
              workers=None, retry_failed=False, shared_dir=True, save_seed=0, progress=True,
              log=True, command=None):
    """Run (or resume) the sweep into the folder `out`.

    Parameters
    ----------
    out : str or path-like
        Results folder (created if needed).
    profile : str or Profile, default "paper"
        ``"paper"``, ``"quick"``, ``"smoke"`` or a :class:`Profile`.
    systems, methods : sequence of str, optional
        Subsets (default: all four of each).
    targets : sequence of (abs, arg), optional
        Default: the paper's six targets.
    n_seeds : int, optional
        Overrides the profile's number of seeds.
    options : dict, optional
        Overrides of :class:`DesignOptions` on top of the profile's.
    n_eval_runs : int, optional
        Overrides the profile's evaluation runs per experiment.
    seeds_per_unit : int, optional
        Seeds per task unit (default: the profile's).
    engine : {"local", "dask"}
    address : str, optional
        Dask scheduler address (``tcp://host:8786``); without it a LocalCluster is started.
    workers : int, optional
        Local worker processes (default: ``os.cpu_count()``, at most the number
        of units); with 1, units run in this process.
    retry_failed : bool, default False
        Run again the runs stored as failed.
    shared_dir : bool, default True
        Workers write their results to `out` themselves (it must be visible to
        them); False: results come back with each unit and are written here.
    save_seed : int or None, default 0
        Seed whose controllers are saved for Figure 3.
    progress : bool, default True
        Progress bar over runs with the estimated time left (on a terminal).
    log : bool, default True
        A line per finished run on stderr (with count and ETA when there is
        no bar). ``OUT/sweep.log`` gets the lines in any case.
    command : str, optional
        Command line recorded in the manifest.

    Returns
    -------
    SweepReport

    Raises
    ------
    TypeError, ValueError
        For a count (`n_seeds`, `n_eval_runs`, `seeds_per_unit`, `workers`)
        that is not a positive int, non-finite or non-positive target
        magnitudes, an unknown engine, profile, system or method.

    Notes
    -----
    Several sweeps may run into one folder at once (or a sweep may be
    started again while one runs): each run is claimed in
    ``OUT/claims/<run id>.claim`` before it starts, so the sweeps share the
    runs and none is done twice. Claims of dead processes are taken over.
    """
    t_start = time.perf_counter()
    if not isinstance(out, (str, os.PathLike)):
        raise TypeError(f"out must be a folder path, got {type(out).__name__}")
    out = os.path.abspath(os.fspath(out))
    profile = get_profile(profile)
    changes = {}
    if n_seeds is not None:
        changes["n_seeds"] = as_positive_int(n_seeds, "n_seeds")
    if options:
        if not isinstance(options, dict):
            raise TypeError(f"options must be a dict, got {type(options).__name__}")
        changes["options"] = dict(options)
    if n_eval_runs is not None:
        changes["n_eval_runs"] = as_positive_int(n_eval_runs, "n_eval_runs")
    if seeds_per_unit is not None:
        changes["seeds_per_unit"] = as_positive_int(seeds_per_unit, "seeds_per_unit")
    if workers is not None:
        workers = as_positive_int(workers, "workers")
    if save_seed is not None:
        as_seed(save_seed, "save_seed")
    if targets is not None:
        targets = _check_targets(targets)
    if changes:
        profile = profile.replace(**changes)
    if engine not in ("local", "dask"):
        raise ValueError(f"engine must be 'local' or 'dask', got {engine!r}")

    runs = plan_runs(profile, systems, methods, targets)
    for sub in (_RUNS, _CONTROLLERS):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    clean_stale_temp_files(out)
    stored = _stored_status(out)
    pending = [r for r in runs if r.run_id not in stored
               or (retry_failed and stored[r.run_id] != "ok")]
    report = SweepReport(out, n_planned=len(runs), n_skipped=len(runs) - len(pending))
    held = []
    if not shared_dir:
        # Workers cannot see the folder, so this process claims for them.
        held = [r for r in pending if claim_run(out, r.run_id)]
        report.n_elsewhere = len(pending) - len(held)
        pending = held
    units = plan_units(pending, profile.seeds_per_unit)
    if workers is None:
        workers = max(1, min(os.cpu_count() or 1, len(units)))
    selection = {"systems": sorted({r.system for r in runs}, key=[r.system for r in runs].index),
                 "methods": sorted({r.method for r in runs}, key=[r.method for r in runs].index),
                 "targets": sorted({(r.abs_lambda, r.arg_lambda) + r.more for r in runs},
                                   key=[(r.abs_lambda, r.arg_lambda) + r.more for r in runs].index),
                 "seeds": sorted({r.seed for r in runs})}
    env = environment_info()
    session = {"session_id": f"{_now()}-{os.getpid()}", "command": command, "started": _now(),
               "engine": engine, "address": address, "workers": workers,
               "host": socket.gethostname(), "pid": os.getpid(), "host_tag": _host_tag(),
               "machine": env["machine"], "versions": env["versions"], "git": env["git"],
               "load_average_start": _loadavg(), "n_planned": len(runs),
               "n_skipped": report.n_skipped, "n_pending": len(pending), "n_units": len(units),
               "status": "running", "wall_time": 0.0}
    _update_manifest(out, profile, selection, session)

    prog = _Progress(out, units, progress and bool(pending), log, session=session["session_id"])
    executor = None
    status = "interrupted"
    try:
        if units:
            if engine == "dask":
                executor = _DaskEngine(address, workers)
            elif workers > 1:
                executor = _LokyEngine(workers)
            else:
                executor = _InProcess(prog)
            writer_out = out if shared_dir else None
            futures = {executor.submit(run_unit, u, writer_out, save_seed=save_seed,
                                       return_controllers=not shared_dir, claim=shared_dir,
                                       retry_failed=retry_failed,
                                       session=session["session_id"]): u for u in units}
            remaining = dict(futures)
            last_manifest = time.perf_counter()
            while remaining:
                finished = [f for f in remaining if f.done()]
                if not finished:
                    time.sleep(0.5)
                for f in finished:
                    unit = remaining.pop(f)
                    try:
                        results = f.result()
                    except Exception as exc:   # a worker died or the cluster failed
                        report.n_lost += sum(r.run_id not in prog.seen for r in unit.runs)
                        report.errors.append(f"{unit.name}: {type(exc).__name__}: {exc}")
                        warnings.warn(f"task unit {unit.name} did not finish: "
                                      f"{type(exc).__name__}: {exc}", RuntimeWarning,
                                      stacklevel=2)
                        continue
                    for rec, blob in results:
                        if not shared_dir:
                            _store(out, rec, blob)
                            release_claim(out, rec["id"])
                        prog.record(rec)
                    done = {rec["id"] for rec, _ in results}
                    # Runs the worker left to another live sweep (or found finished).
                    report.n_elsewhere += sum(r.run_id not in done for r in unit.runs)
                    session["wall_time"] = time.perf_counter() - t_start
                    _update_manifest(out, profile, selection, session)
                    last_manifest = time.perf_counter()
                prog.poll()
                if time.perf_counter() - last_manifest > 10:
                    session["wall_time"] = time.perf_counter() - t_start
                    _update_manifest(out, profile, selection, session)
                    last_manifest = time.perf_counter()
        status = "complete" if report.n_lost == 0 else "incomplete"
    finally:
        kill = status == "interrupted"
        if executor is not None and not isinstance(executor, _InProcess):
            try:
                executor.shutdown(kill=kill)
            except Exception:          # pragma: no cover - best effort on the way out
                pass
        for r in held:
            release_claim(out, r.run_id)
        prog.poll()
        prog.close()
        report.n_ok, report.n_failed = prog.n_ok, prog.n_failed
        report.wall_time = time.perf_counter() - t_start
        session.update(status=status, finished=_now(), wall_time=report.wall_time,
                       load_average_end=_loadavg(), n_ok=report.n_ok, n_failed=report.n_failed,
                       n_lost=report.n_lost, n_elsewhere=report.n_elsewhere)
        try:
            _update_manifest(out, profile, selection, session)
        except Exception:              # pragma: no cover
            pass
    return report


def _check_targets(targets):
    import math
    out = []
    for t in targets:
        try:
            a, g = (float(v) for v in t)
        except (TypeError, ValueError):
            raise TypeError(f"targets must be (abs, arg) pairs of numbers, got {t!r}") from None
        if not (math.isfinite(a) and math.isfinite(g)) or a <= 0:
            raise ValueError(f"targets: each (abs, arg) needs a finite abs > 0 and a finite arg, "
                             f"got {t!r}")
        out.append((a, g))
    if not out:
        raise ValueError("targets must not be empty")
    return out
