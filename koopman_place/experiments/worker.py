"""The worker: one task unit designs and evaluates its runs and stores each record."""

import dataclasses
import functools
import os
import socket
import tempfile
import threading
import time
import traceback

import numpy as np


from .profiles import _CONTROLLERS, _RUNS
from .store import _dumps, _json_safe, claim_run, read_record, release_claim, write_atomic
from .provenance import _now, environment_info

__all__ = ['run_unit']


_local = threading.local()


def _plant(name):
    """One plant per system per thread, so its compiled simulators are built once per worker."""
    cache = getattr(_local, "plants", None)
    if cache is None:
        cache = _local.plants = {}
    if name not in cache:
        import systems
        cache[name] = systems.get_system(name)
    return cache[name]


def _subsample(n, n_points):
    if n <= n_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, n_points).round().astype(int))


def _binned_mean(x, y, n_points):
    if len(x) <= n_points:
        return np.asarray(x), np.asarray(y)
    edges = np.linspace(0, len(x), n_points + 1).astype(int)
    xs = [x[b - 1] for a, b in zip(edges[:-1], edges[1:]) if b > a]
    ys = [np.mean(y[a:b]) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    return np.asarray(xs), np.asarray(ys)


def _training_summary(ctrl, n_points=50):
    info, h = ctrl.info, ctrl.history
    keys = ("stop_epoch", "stop_reason", "best_epoch", "n_skipped", "best_validation_error",
            "sn_best_epoch", "sn_validation_loss", "sn_wall_time", "batch_wall_time",
            "starts", "restarts", "backtrack_epochs")
    out = {k: info[k] for k in keys if k in info}
    if len(h.get("validation_error", ())):
        ve, vep = np.asarray(h["validation_error"]), np.asarray(h["validation_epoch"])
        idx = _subsample(len(ve), n_points)
        out["validation_curve"] = {"epoch": vep[idx], "error": ve[idx]}
        out["initial_validation_error"] = float(ve[0])
        out["final_validation_error"] = float(ve[-1])
    if len(h.get("mean_reward", ())):
        ep, r = _binned_mean(np.asarray(h["epoch"]), np.asarray(h["mean_reward"]), n_points)
        out["reward_curve"] = {"epoch": ep, "mean_reward": r}
    if len(h.get("validation_loss", ())):
        vl = np.asarray(h["validation_loss"])
        tl = np.asarray(h.get("train_loss", np.full_like(vl, np.nan)))
        idx = _subsample(len(vl), n_points)
        out["sn_loss_curve"] = {"epoch": idx + 1, "train_loss": tl[idx],
                                "validation_loss": vl[idx]}
        out["sn_epochs"] = int(len(vl))
    return out


def _base_record(run, unit_name, session=None):
    env = environment_info()
    return {"id": run.run_id, "session": session, "config": run.config, "profile": run.profile,
            "system": run.system, "method": run.method, "seed": run.seed,
            "target": {"abs": run.abs_lambda, "arg": run.arg_lambda, "more": list(run.more),
                       "poles": [[p.real, p.imag] for p in run.poles]},
            "unit": unit_name, "host": socket.gethostname(), "pid": os.getpid(),
            "finished_at": _now(), "versions": env["versions"], "git_commit": env["git"]["commit"],
            "git_dirty": env["git"]["dirty"], "machine": env["machine"]}


def _failed_record(run, unit_name, stage, exc_text, session=None):
    rec = _base_record(run, unit_name, session)
    lines = [ln for ln in exc_text.strip().splitlines() if ln.strip()]
    rec.update(status="failed", stage=stage, error=lines[-1] if lines else "", traceback=exc_text)
    return rec


def _controller_bytes(ctrl):
    fd, tmp = tempfile.mkstemp(suffix=".npz")
    os.close(fd)
    try:
        ctrl.save(tmp)
        with open(tmp, "rb") as fh:
            return fh.read()
    finally:
        os.remove(tmp)


def _store(out, record, ctrl_bytes):
    """Write a run's controller (if any) and then its record: a record implies its controller."""
    if ctrl_bytes is not None:
        path = os.path.join(out, _CONTROLLERS, record["id"] + ".npz")
        write_atomic(path, ctrl_bytes)
        record["controller"] = os.path.join(_CONTROLLERS, record["id"] + ".npz")
    write_atomic(os.path.join(out, _RUNS, record["id"] + ".json"), _dumps(record))


_watchdog = []


def _watch_parent(parent_pid):
    """Exit this worker process when the sweep that started it is gone.

    A pool worker whose parent was killed (SIGKILL leaves no time to stop the
    pool) would otherwise finish its unit, then idle forever. Exiting at any
    moment is safe: files are only ever replaced atomically, and the
    temporary file of a dead process is cleaned by the next sweep.
    """
    if _watchdog or parent_pid is None:
        return

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(3)

    t = threading.Thread(target=watch, name="koopman_place-parent-watch", daemon=True)
    t.start()
    _watchdog.append(t)


def _claim_runs(unit, out, retry_failed):
    """The runs of `unit` this process claims: not claimed by a live process, not already done."""
    mine = []
    for r in unit.runs:
        if not claim_run(out, r.run_id):
            continue
        path = os.path.join(out, _RUNS, r.run_id + ".json")
        rec = read_record(path) if os.path.exists(path) else None
        if rec is not None and (rec["status"] == "ok" or not retry_failed):
            release_claim(out, r.run_id)      # another sweep finished it meanwhile
            continue
        mine.append(r)
    return mine


def run_unit(unit, out=None, *, save_seed=0, on_record=None, return_controllers=False,
             parent_pid=None, claim=False, retry_failed=False, session=None):
    """Design and evaluate every run of a task unit; the worker function of the sweep.

    Each method of the unit is one :func:`design_many` call over all its runs
    (koopman after sn, reusing its SN fits). Exceptions are caught per method
    (design) and per run (evaluation) and stored as failed records.

    Parameters
    ----------
    unit : Unit
    out : str, optional
        Results folder to write to as soon as each run is done (None: do not write).
    save_seed : int or None, default 0
        Save the controllers of this seed (Figure 3); None saves none.
    on_record : callable, optional
        Called with each record when it is written (in-process progress).
    return_controllers : bool, default False
        Return the controllers' ``.npz`` bytes with the records (when the
        caller, not this worker, writes the files).
    parent_pid : int, optional
        In a local pool worker: the sweep's pid; the worker exits if it dies.
    claim : bool, default False
        With `out`: claim each run first (:func:`~koopman_place.experiments.store.claim_run`)
        and leave out the runs another live sweep holds or has finished.
    retry_failed : bool, default False
        With `claim`: a run stored as failed is done again (else it counts as done).
    session : str, optional
        The sweep session's id, stored in each record.

    Returns
    -------
    list of (dict, bytes or None)
        The records, and the controller bytes when asked for.
    """
    import torch

    from ..design import design_many
    _watch_parent(parent_pid)
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    results = []
    claimed = []
    emit = functools.partial(_emit, out, on_record=on_record,
                             return_controllers=return_controllers, release=bool(claim))
    try:
        if claim and out is not None:
            claimed = _claim_runs(unit, out, retry_failed)
            unit = dataclasses.replace(unit, runs=claimed)
        plant = _plant(unit.system)
        sn_fits = {}
        for method in unit.methods:
            runs = [r for r in unit.runs if r.method == method]
            if not runs:
                continue
            t0 = time.perf_counter()
            try:
                uses_sn = method in ("sn", "koopman", "pathwise")
                ctrls = design_many(plant, [(r.poles, r.seed) for r in runs], method,
                                    sn_fits=sn_fits if uses_sn else None, **unit.options)
            except Exception:
                tb = traceback.format_exc()
                for r in runs:
                    results.append(emit(_failed_record(r, unit.name, "design", tb, session), None))
                continue
            design_wall = time.perf_counter() - t0
            if any(c.info.get("stop_reason") == "interrupted" for c in ctrls):
                # The engine turns Ctrl-C into an early stop with the best
                # parameters so far: right for a user, wrong for the sweep, whose
                # results must be the protocol's. Store nothing; stop the sweep.
                raise KeyboardInterrupt(f"training of {unit.name} ({method}) was interrupted")
            reused = method == "koopman" and "sn" in unit.methods
            for r, ctrl in zip(runs, ctrls):
                t1 = time.perf_counter()
                try:
                    report = ctrl.evaluation_report(n_runs=r.n_eval_runs, seed=r.eval_seed)
                    err = report["errors"][ctrl.options.matching]
                    if err.size == 0 or not np.isfinite(err).all():
                        raise FloatingPointError(
                            f"the evaluation gave {err.size} errors, "
                            f"{int(np.count_nonzero(~np.isfinite(err)))} of them non-finite: "
                            f"a finished run needs a finite MAE")
                    blob = _controller_bytes(ctrl) if r.seed == save_seed else None
                except Exception:
                    results.append(emit(_failed_record(r, unit.name, "evaluation",
                                                       traceback.format_exc(), session), None))
                    continue
                eval_wall = time.perf_counter() - t1
                rec = _base_record(r, unit.name, session)
                # The batch's wall time shared equally: info["wall_time"] is not
                # computed the same way by every method.
                design_share = design_wall / len(runs)
                near, one = report["errors"]["nearest"], report["errors"]["one-to-one"]
                rec.update(status="ok", mae_runs=err, mae=float(np.mean(err)),
                           mae_std=float(np.std(err)), matching=ctrl.options.matching,
                           mae_nearest=float(np.mean(near)), mae_one_to_one=float(np.mean(one)),
                           mae_runs_nearest=near, mae_runs_one_to_one=one,
                           n_constant=int(report["constant"].sum()),
                           n_saturated=int(report["saturated"].sum()),
                           n_degenerate=int((report["constant"] | report["saturated"]).sum()),
                           flag=ctrl.info.get("flag"), flags=ctrl.info.get("flags", []),
                           check_error=ctrl.info.get("check_error"), init=ctrl.info.get("init"),
                           wall_time=design_share + eval_wall,
                           design_wall_time=design_share, eval_wall_time=eval_wall,
                           batch_size=len(runs), batch_wall_time=design_wall,
                           sn_fit_reused=reused if method == "koopman" else None,
                           training=_training_summary(ctrl))
                results.append(emit(rec, blob))
    finally:
        torch.set_num_threads(n_threads)
        for r in claimed:
            release_claim(out, r.run_id)
    return results


def _emit(out, record, blob, *, on_record, return_controllers, release=False):
    record = _json_safe(record)
    if out is not None:
        _store(out, record, blob)
        if release:
            release_claim(out, record["id"])
    elif blob is not None:
        record["controller"] = os.path.join(_CONTROLLERS, record["id"] + ".npz")
    if on_record is not None:
        on_record(record)
    return record, (blob if return_controllers else None)
