"""Provenance of a run: git commit, package versions, machine."""

import datetime
import functools
import os
import platform
import subprocess

import numpy as np



__all__ = ['environment_info']


@functools.lru_cache(maxsize=1)
def _git_info():
    folder = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "-C", folder, "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10)
        if commit.returncode != 0:
            return {"commit": "unknown", "dirty": None}
        status = subprocess.run(["git", "-C", folder, "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=10)
        return {"commit": commit.stdout.strip(),
                "dirty": bool(status.stdout.strip()) if status.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None}


@functools.lru_cache(maxsize=1)
def _versions():
    import casadi
    import scipy
    import torch

    import koopman_place
    return {"python": platform.python_version(), "torch": torch.__version__,
            "casadi": casadi.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "koopman_place": getattr(koopman_place, "__version__", "unknown")}


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def environment_info():
    """Versions, git commit and machine of this process (stored in every record)."""
    info = {"versions": _versions(), "git": _git_info(),
            "machine": {"platform": platform.platform(), "cpu": _cpu_model(),
                        "cpu_count": os.cpu_count()}}
    return info


def _now():
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _hms(seconds):
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def _loadavg():
    try:
        return list(os.getloadavg())
    except (OSError, AttributeError):
        return None
