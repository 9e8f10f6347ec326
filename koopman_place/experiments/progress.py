"""Reporting: run lines, the sweep report and the progress display."""

import dataclasses
import json
import os
import sys
import time



from .profiles import EVAL_SEED_OFFSET, _LOG, _MANIFEST, _RUNS, _SCHEMA
from .planning import _run_costs
from .store import _json_safe, read_manifest, read_records, record_problem, write_atomic
from .provenance import _hms, _now

__all__ = ['SweepReport', 'format_run_line']


def format_run_line(record):
    """The per-run log line: system, method, target, seed, MAE, wall time."""
    t = record["target"]
    head = (f"{record['system']:<15} {record['method']:<7} |lam|={t['abs']:.2f} "
            f"arg={t['arg']:.1f} seed={record['seed']:<2}")
    if record.get("status") != "ok":
        return f"{head} FAILED ({record.get('stage')}): {record.get('error', '')}"
    tr = record.get("training", {})
    stop = ""
    if tr.get("stop_epoch") is not None:
        stop = f" epochs={tr['stop_epoch']} ({tr.get('stop_reason')})"
    mae = record.get("mae")
    mae = "nan" if mae is None else f"{mae:.4f}"
    return f"{head} mae={mae} wall={record.get('wall_time', float('nan')):6.1f}s{stop}"


@dataclasses.dataclass
class SweepReport:
    """What a call of :func:`run_sweep` did.

    Attributes
    ----------
    out : str
    n_planned : int
        Runs of the sweep.
    n_skipped : int
        Runs already stored before this call (finished, or failed without retry).
    n_ok, n_failed : int
        Runs finished and failed in this call.
    n_lost : int
        Runs of units that did not return (a worker died); rerun to resume.
    n_elsewhere : int
        Runs left to another sweep running into the same folder (claimed by
        it), or finished by it in the meantime.
    wall_time : float
        Seconds of this call.
    """

    out: str
    n_planned: int
    n_skipped: int
    n_ok: int = 0
    n_failed: int = 0
    n_lost: int = 0
    n_elsewhere: int = 0
    wall_time: float = 0.0
    errors: list = dataclasses.field(default_factory=list)

    @property
    def complete(self):
        return self.n_lost == 0 and self.n_failed == 0


class _Progress:
    """Progress bar over runs, plus a log line per run (stderr and ``OUT/sweep.log``)."""

    def __init__(self, out, units, show, log, session=None):
        self.out = out
        self.session = session
        # Estimated cost of each run: the ETA weighs runs by it, since the
        # costly units are scheduled first and runs arrive in bursts.
        self.cost = {}
        for u in units:
            c = _run_costs(u.system, u.options)
            self.cost.update({r.run_id: c.get(r.method, 1.0) for r in u.runs})
        self.total_cost = sum(self.cost.values())
        self.done_cost = 0.0
        self.pending = set(self.cost)
        self.seen = set()
        self.show = show
        self.log = log
        self.n_ok = self.n_failed = 0
        self.t0 = time.perf_counter()
        self.bar = None
        # A bar on a terminal; elsewhere (logs, CI) each line carries the count and ETA.
        if show and sys.stderr.isatty():
            from tqdm.auto import tqdm
            self.bar = tqdm(total=len(self.pending), unit="run", desc="sweep", file=sys.stderr,
                            dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} runs "
                                       "[{elapsed} elapsed, {postfix}]")
            self.bar.set_postfix_str("eta unknown")

    def record(self, rec):
        if rec["id"] in self.seen or rec["id"] not in self.pending:
            return
        self.seen.add(rec["id"])
        if rec.get("status") == "ok":
            self.n_ok += 1
        else:
            self.n_failed += 1
        self.done_cost += self.cost.get(rec["id"], 0.0)
        line = format_run_line(rec)
        with open(os.path.join(self.out, _LOG), "a") as fh:
            fh.write(f"{_now()} {line}\n")
        elapsed = time.perf_counter() - self.t0
        eta = elapsed * max(self.total_cost - self.done_cost, 0.0) / max(self.done_cost, 1e-12)
        if self.bar is not None:
            if self.log:
                self.bar.write(line, file=sys.stderr)
            self.bar.set_postfix_str(f"eta {_hms(eta)}", refresh=False)
            self.bar.update(1)
        elif self.log:
            # No bar (not a terminal): each line carries the count and the ETA.
            print(f"[{len(self.seen)}/{len(self.pending)} elapsed {_hms(elapsed)} "
                  f"eta {_hms(eta)}] {line}", file=sys.stderr, flush=True)

    def poll(self):
        """Pick up records that workers wrote since the last poll."""
        folder = os.path.join(self.out, _RUNS)
        try:
            names = os.listdir(folder)
        except OSError:
            return
        for name in names:
            rid = name[:-5]
            if not name.endswith(".json") or rid not in self.pending or rid in self.seen:
                continue
            try:
                with open(os.path.join(folder, name)) as fh:
                    rec = json.load(fh)
            except (OSError, ValueError):
                continue
            # Another sweep into the same folder writes records too: count ours only.
            if record_problem(rec, rid) is None and (self.session is None
                                                      or rec.get("session") == self.session):
                self.record(rec)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _stored_status(out):
    status = {}
    for rec in read_records(out):
        status[rec.get("id")] = rec.get("status")
    return status


def _update_manifest(out, profile, selection, session):
    # Two sweeps into one folder update the manifest in turn, so that
    # neither drops the other's session.
    with _manifest_lock(out):
        _update_manifest_locked(out, profile, selection, session)


class _manifest_lock:
    def __init__(self, out, timeout=30.0):
        self.path = os.path.join(out, _MANIFEST + ".lock")
        self.timeout = timeout
        self.held = False

    def __enter__(self):
        t0 = time.time()
        while True:
            try:
                os.close(os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
                self.held = True
                return self
            except FileExistsError:
                try:
                    if time.time() - os.stat(self.path).st_mtime > self.timeout:
                        os.remove(self.path)          # left by a killed process
                        continue
                except OSError:
                    continue
                if time.time() - t0 > self.timeout:
                    return self                       # best effort: write unlocked
                time.sleep(0.02)

    def __exit__(self, *exc):
        if self.held:
            try:
                os.remove(self.path)
            except FileNotFoundError:
                pass
        return False


def _update_manifest_locked(out, profile, selection, session):
    manifest = read_manifest(out)
    manifest.setdefault("schema", _SCHEMA)
    manifest.setdefault("created", _now())
    manifest["profile"] = profile.name
    manifest["profile_settings"] = {"n_seeds": profile.n_seeds,
                                    "n_eval_runs": profile.n_eval_runs,
                                    "options": profile.options,
                                    "seeds_per_unit": profile.seeds_per_unit,
                                    "description": profile.description}
    manifest["design_options"] = {k: v for k, v in profile.design_options().to_json().items()
                                  if k not in ("progress", "callback")}
    manifest["selection"] = selection
    manifest["eval_seed_rule"] = f"eval seed = {EVAL_SEED_OFFSET} + seed"
    sessions = manifest.setdefault("sessions", [])
    for i, s in enumerate(sessions):
        if s.get("session_id") == session["session_id"]:
            sessions[i] = session
            break
    else:
        sessions.append(session)
    write_atomic(os.path.join(out, _MANIFEST), json.dumps(_json_safe(manifest), indent=1) + "\n")
