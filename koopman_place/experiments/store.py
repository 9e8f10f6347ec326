"""The record store: atomic writes, run records, the manifest, stale temporary files."""

import hashlib
import json
import os
import socket
import time
import warnings

import numpy as np


from .._files import write_atomic as _write_atomic
from .profiles import _CONTROLLERS, _MANIFEST, _RUNS, _TMP_PREFIX, _TMP_SUFFIX

__all__ = ['clean_stale_temp_files', 'read_manifest', 'read_records', 'write_atomic']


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


def read_records(out):
    """All run records stored in `out` (finished and failed), in file-name order.

    Temporary files are ignored; an unreadable file is skipped with a warning.
    """
    folder = os.path.join(out, _RUNS)
    if not os.path.isdir(folder):
        return []
    records = []
    for name in sorted(os.listdir(folder)):
        if name.startswith(".") or not name.endswith(".json"):
            continue
        try:
            with open(os.path.join(folder, name)) as fh:
                records.append(json.load(fh))
        except (OSError, ValueError) as exc:
            warnings.warn(f"skipping unreadable result file {name}: {exc}", RuntimeWarning,
                          stacklevel=2)
    return records


def read_manifest(out):
    """The sweep manifest ``OUT/sweep.json`` as a dict (empty if there is none)."""
    try:
        with open(os.path.join(out, _MANIFEST)) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return {}
