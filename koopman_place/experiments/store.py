"""The record store: atomic writes, run records, the manifest, stale temporary files."""

import hashlib
import json
import os
import socket
import time
import warnings

import numpy as np


from .._files import write_atomic as _write_atomic
from .profiles import _CLAIMS, _CONTROLLERS, _MANIFEST, _RUNS, _TMP_PREFIX, _TMP_SUFFIX

__all__ = ['claim_run', 'release_claim', 'clean_stale_temp_files', 'read_manifest', 'read_records', 'record_problem',
           'write_atomic']


def _host_tag():
    return hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]


def write_atomic(path, data):
    """Write `data` (bytes or str) to `path` atomically and durably (:func:`koopman_place._files.write_atomic`).

    The temporary file is named after this process and host, so that
    :func:`clean_stale_temp_files` can tell a dead writer's leftovers.
    """
    _write_atomic(path, data, prefix=f"{_TMP_PREFIX}{os.getpid()}.{_host_tag()}.",
                  suffix=_TMP_SUFFIX)


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: A claim of another host counts as stale after this many seconds (its pid cannot be checked).
CLAIM_TIMEOUT = 86_400.0


def _claim_path(out, run_id):
    return os.path.join(out, _CLAIMS, run_id + ".claim")


def _read_claim(path):
    try:
        with open(path) as fh:
            data = json.load(fh)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return None


def claim_owner_alive(claim, path=None, timeout=CLAIM_TIMEOUT):
    """True when the process that wrote `claim` (a dict) may still be working on it."""
    if claim is None:           # vanished in the meantime, or being written: not stale
        return True
    pid, tag = claim.get("pid"), claim.get("host_tag")
    if tag == _host_tag() and isinstance(pid, int) and not isinstance(pid, bool):
        return _pid_alive(pid)
    t = claim.get("time")
    if not isinstance(t, (int, float)) and path is not None:
        try:
            t = os.stat(path).st_mtime
        except OSError:
            return True
    return isinstance(t, (int, float)) and time.time() - t < timeout


def _create_claim(path):
    body = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "host_tag": _host_tag(),
                       "time": time.time()})
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(body)
    return True


def claim_run(out, run_id, timeout=CLAIM_TIMEOUT):
    """Claim run `run_id` of the sweep folder `out` for this process; True if it is ours.

    The claim is the file ``OUT/claims/<run id>.claim``, created atomically
    (``O_CREAT | O_EXCL``) with this process's pid, host and time, so that
    two sweeps into one folder share the runs instead of both doing them. A
    claim held by a live process is respected; one whose process is dead
    (same host), or older than `timeout` seconds (another host), is taken
    over. Release it with :func:`release_claim` once the run's record is
    written.
    """
    folder = os.path.join(out, _CLAIMS)
    os.makedirs(folder, exist_ok=True)
    path = _claim_path(out, run_id)
    if _create_claim(path):
        return True
    claim = _read_claim(path)
    if claim is not None and claim.get("pid") == os.getpid() and claim.get("host_tag") == _host_tag():
        return True
    if claim_owner_alive(claim, path, timeout):
        return False
    # Take over a stale claim under a lock, so that two sweeps that both
    # found it stale do not both take it.
    lock = path + ".lock"
    if not _create_claim(lock):
        try:
            if time.time() - os.stat(lock).st_mtime > 60:
                os.remove(lock)       # left by a process killed mid-takeover
        except OSError:
            pass
        return False
    try:
        if claim_owner_alive(_read_claim(path), path, timeout):
            return False
        try:
            os.remove(path)
        except FileNotFoundError:
            pass
        return _create_claim(path)
    finally:
        try:
            os.remove(lock)
        except FileNotFoundError:
            pass


def release_claim(out, run_id):
    """Remove this process's claim of `run_id` (no-op when it holds none)."""
    path = _claim_path(out, run_id)
    claim = _read_claim(path)
    if claim and claim.get("pid") == os.getpid() and claim.get("host_tag") == _host_tag():
        try:
            os.remove(path)
        except FileNotFoundError:
            pass


def clean_stale_temp_files(out, max_age=86_400.0):
    """Delete temporary files left in `out`'s folders by dead writers; returns their number.

    A temporary file of this host is stale when its writer's pid is gone;
    one of another host (shared file systems) when older than `max_age` seconds.
    """
    removed = 0
    host = _host_tag()
    for sub in ("", _RUNS, _CONTROLLERS):
        folder = os.path.join(out, sub)
        if not os.path.isdir(folder):
            continue
        for entry in os.scandir(folder):
            if not (entry.name.startswith(_TMP_PREFIX) and entry.name.endswith(_TMP_SUFFIX)):
                continue
            parts = entry.name[len(_TMP_PREFIX):].split(".")
            try:
                pid, tag = int(parts[0]), parts[1]
            except (IndexError, ValueError):
                pid, tag = None, None
            try:
                age = time.time() - entry.stat().st_mtime
            except FileNotFoundError:
                continue
            stale = (age > max_age) if tag != host or pid is None else not _pid_alive(pid)
            if stale:
                try:
                    os.remove(entry.path)
                    removed += 1
                except FileNotFoundError:
                    pass
    return removed


def _json_safe(obj):
    """JSON-safe copy: numpy to Python, non-finite floats to None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, complex):
        return [obj.real, obj.imag]
    return obj


def _dumps(record):
    return json.dumps(_json_safe(record), indent=1, sort_keys=True, allow_nan=False) + "\n"


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def record_problem(record, expected_id=None):
    """Why `record` is not a valid run record, or None when it is.

    A record is a dict with a string ``id`` (equal to `expected_id`, its file
    name, when given), a ``status`` of ``"ok"`` or ``"failed"``, the strings
    ``system`` and ``method``, an int ``seed`` and a ``target`` with numbers
    ``abs`` and ``arg``. A finished (``"ok"``) record also needs a finite
    number ``mae`` and a non-empty list ``mae_runs`` of numbers.

    Examples
    --------
    >>> record_problem([])
    'not a JSON object (got list)'
    """
    if not isinstance(record, dict):
        return f"not a JSON object (got {type(record).__name__})"
    if not isinstance(record.get("id"), str):
        return "no string 'id'"
    if expected_id is not None and record["id"] != expected_id:
        return f"its id {record['id']!r} is not its file name"
    if record.get("status") not in ("ok", "failed"):
        return f"status must be 'ok' or 'failed', got {record.get('status')!r}"
    for key in ("system", "method"):
        if not isinstance(record.get(key), str):
            return f"no string {key!r}"
    seed = record.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        return f"seed must be an int, got {seed!r}"
    t = record.get("target")
    if not isinstance(t, dict) or not all(_is_number(t.get(k)) for k in ("abs", "arg")):
        return "no target with numbers 'abs' and 'arg'"
    if record["status"] == "ok":
        mae = record.get("mae")
        if not _is_number(mae) or not np.isfinite(mae):
            return f"a finished record needs a finite number 'mae', got {mae!r}"
        runs = record.get("mae_runs", [mae])
        if not isinstance(runs, list) or not runs or not all(_is_number(v) for v in runs):
            return "a finished record needs a non-empty list of numbers 'mae_runs'"
    return None


def read_record(path):
    """One run record from `path`, or None (with a warning naming the file) if it is damaged."""
    name = os.path.basename(path)
    try:
        with open(path) as fh:
            rec = json.load(fh)
    except (OSError, ValueError) as exc:
        warnings.warn(f"skipping unreadable result file {path}: {exc}; the run will be redone",
                      RuntimeWarning, stacklevel=3)
        return None
    why = record_problem(rec, name[:-len(".json")] if name.endswith(".json") else None)
    if why is not None:
        warnings.warn(f"skipping damaged result file {path}: {why}; the run will be redone",
                      RuntimeWarning, stacklevel=3)
        return None
    return rec


def read_records(out):
    """All valid run records stored in `out` (finished and failed), in file-name order.

    Temporary files are ignored; an unreadable or malformed file (see
    :func:`record_problem`) is skipped with a ``RuntimeWarning`` that names
    it, so it is neither counted nor tabulated, and a sweep redoes its run.
    """
    folder = os.path.join(out, _RUNS)
    if not os.path.isdir(folder):
        return []
    records = []
    for name in sorted(os.listdir(folder)):
        if name.startswith(".") or not name.endswith(".json"):
            continue
        rec = read_record(os.path.join(folder, name))
        if rec is not None:
            records.append(rec)
    return records


def _session_dead(session):
    """True when `session` is marked running but its process is gone (this host only)."""
    if session.get("status") != "running":
        return False
    pid = session.get("pid")
    if pid is None:          # manifests written before the pid was recorded
        try:
            pid = int(str(session.get("session_id", "")).rsplit("-", 1)[1])
        except (IndexError, ValueError):
            return False
    same_host = (session.get("host_tag") == _host_tag() if "host_tag" in session
                 else session.get("host") == socket.gethostname())
    if not same_host or isinstance(pid, bool) or not isinstance(pid, int):
        return False
    return pid != os.getpid() and not _pid_alive(pid)


def read_manifest(out):
    """The sweep manifest ``OUT/sweep.json`` as a dict (empty if there is none).

    A session still marked ``"running"`` whose process (on this host) is
    gone was killed: it comes back with status ``"dead"``, and the next
    sweep writes that down.
    """
    path = os.path.join(out, _MANIFEST)
    try:
        with open(path) as fh:
            manifest = json.load(fh)
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        warnings.warn(f"ignoring unreadable sweep manifest {path}: {exc}", RuntimeWarning,
                      stacklevel=2)
        return {}
    if not isinstance(manifest, dict):
        warnings.warn(f"ignoring sweep manifest {path}: not a JSON object", RuntimeWarning,
                      stacklevel=2)
        return {}
    sessions = manifest.get("sessions")
    if not isinstance(sessions, list):
        manifest.pop("sessions", None)
        return manifest
    manifest["sessions"] = [s for s in sessions if isinstance(s, dict)]
    for session in manifest["sessions"]:
        if _session_dead(session):
            session["status"] = "dead"
    return manifest
