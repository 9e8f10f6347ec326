"""The Table 1 experiment sweep: systems x targets x methods x seeds, resumable, local or on Dask.

One *run* is one ``(system, target, method, seed)``: design a controller with
:func:`koopman_place.design_many`, then evaluate it on 50 deterministic
closed-loop runs (:meth:`PolePlacementController.evaluate`). Each run is
stored as one JSON file, ``OUT/runs/<run id>.json``, whose name is a hash of
the run's canonical configuration (system, target, method, seed, evaluation
settings and every :class:`~koopman_place.DesignOptions` field). A sweep
skips runs whose file exists, so rerunning the same command resumes it.

Profiles
--------
``paper``
    The paper's protocol: 10 seeds, the :class:`DesignOptions` defaults
    (at most 10,000 policy-gradient epochs, patience 2,000, 100
    identification sequences, 200 SN pretraining epochs), 50 evaluation
    runs per experiment. Hours on a 2-core machine.
``quick``
    A sanity check of the whole pipeline that finishes within 10 minutes on
    2 cores for all 4 systems x 6 targets x 4 methods: 5 seeds, at most
    600 epochs (patience 300), 40 identification sequences, 60 SN
    pretraining epochs (patience 10), 50 evaluation runs. Its numbers are
    *not* the paper's protocol and must not be reported as such.
``smoke``
    Plumbing only (tests, CI): 2 seeds, 5 epochs, T = 50, 5 sequences,
    2 pretraining epochs, 5 evaluation runs. The numbers mean nothing.

Seeds and pairing
-----------------
Experiment ``s`` (``s = 0 .. n_seeds-1``) designs with ``seed=s`` and is
evaluated with ``seed = EVAL_SEED_OFFSET + s`` (10,000 + s) for every method
and target, so the 50 evaluation runs (initial states and measurement noise)
are the same for all methods of one (system, seed): the comparisons are
paired, and the t-test of the tables pairs by seed.

Task units
----------
Runs are grouped into *units*, one ``design_many`` call per method each, so
that the policy-gradient engine trains all targets and several seeds of one
(system, method) as one batched problem. A unit is
``(system, method group, seed chunk)`` with the method groups ``sl``,
``sn + koopman`` and ``rl``: koopman runs after sn in the same process and
reuses its SN fits (same system and seed), and rl and koopman, the two
costly groups, can run on different workers. Units are submitted by
decreasing estimated cost (largest first: a greedy longest-processing-time
schedule), which balances 2 workers even though Rossler costs about twice
the other systems. A policy's result does not depend on its batch-mates, so
a resumed sweep, which regroups only the missing runs, gives the same
numbers as an uninterrupted one.

Results that survive a kill
---------------------------
Every file is written to a temporary name in the same folder, flushed,
fsynced, renamed over its final name with :func:`os.replace` and the folder
fsynced. Readers ignore temporary files; a new sweep deletes those left by
dead processes. A run is written as soon as it is evaluated, so killing the
sweep loses at most the runs still training. A run whose design or
evaluation raises is stored with ``"status": "failed"`` and its traceback;
it is retried only with ``retry_failed=True`` (``--retry-failed``).

Output folder
-------------
``OUT/runs/<id>.json``
    One result per run (config, per-run MAE, mean, training summary,
    wall time, versions, git commit).
``OUT/controllers/<id>.npz``
    The controllers of seed 0 of every method (:meth:`save`), used by
    Figure 3; written before the run's JSON, so a finished run always has it.
``OUT/sweep.json``
    The sweep's manifest: profile, options, sessions with their command,
    engine, machine and wall time.
``OUT/sweep.log``
    One line per finished run.

Engines
-------
``engine="local"`` (default) runs the units on a process pool (joblib's
loky), one torch thread per worker, without any server; ``workers=1`` runs
them in this process. ``engine="dask"`` submits the same units to a Dask
cluster (the ``dask`` extra: ``pip install koopman_place[dask]``)::

    # on the scheduler machine
    dask scheduler                                  # prints tcp://HOST:8786
    # on every worker machine (the package must be installed there too),
    # one single-threaded process per core:
    dask worker tcp://HOST:8786 --nworkers 2 --nthreads 1
    # anywhere
    koopman-place reproduce --profile paper --engine dask --address tcp://HOST:8786 --out results

Workers write their result files to ``out`` directly, so it must be a
folder every worker sees (a shared file system). Without one, pass
``shared_dir=False`` (``--no-shared-dir``): results then travel back with
each unit and this process writes them. Without ``address``, ``engine="dask"``
starts a ``distributed.LocalCluster`` of ``workers`` single-threaded processes.

Examples
--------
>>> from koopman_place.sweep import run_sweep
>>> report = run_sweep("/tmp/kp_smoke", "smoke", systems=["vanderpol"],
...                    methods=["sl"], progress=False)        # doctest: +SKIP
>>> report.n_ok                                                 # doctest: +SKIP
12
"""

import dataclasses
import datetime
import functools
import hashlib
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import warnings

import numpy as np

__all__ = ["Profile", "PROFILES", "TARGETS", "METHOD_GROUPS", "EVAL_SEED_OFFSET", "RunSpec", "Unit",
           "SweepReport", "get_profile", "eval_seed", "target_poles", "run_config", "run_id",
           "plan_runs", "plan_units", "run_unit", "run_sweep", "read_records", "read_manifest",
           "clean_stale_temp_files", "write_atomic", "format_run_line", "environment_info"]

#: The paper's six targets as ``(|lambda|, arg lambda)``; the poles are ``{lambda, conj(lambda)}``.
TARGETS = ((1.0, 0.0), (1.0, 0.1), (1.0, 0.2), (1.0, 0.3), (0.96, 0.2), (0.92, 0.2))

#: Methods run together in one unit, in this order (koopman reuses the SN fits of sn).
METHOD_GROUPS = (("sl",), ("sn", "koopman"), ("rl",))

#: Evaluation seed of experiment ``s``: ``EVAL_SEED_OFFSET + s``, for every method and target.
EVAL_SEED_OFFSET = 10_000

# Cost of policy-gradient training relative to the other systems: Rossler's
# integrator (40 RK4 substeps, D = 3) makes its epochs about 1.8 times dearer.
_SYSTEM_COST = {"rossler": 1.8}
_SCHEMA = 1
_RUNS = "runs"
_CONTROLLERS = "controllers"
_MANIFEST = "sweep.json"
_LOG = "sweep.log"
_TMP_PREFIX = ".tmp."
_TMP_SUFFIX = ".part"


# ---------------------------------------------------------------- profiles

@dataclasses.dataclass(frozen=True)
class Profile:
    """A named sweep protocol.

    Attributes
    ----------
    name : str
    n_seeds : int
        Experiments per (system, target, method): seeds ``0 .. n_seeds-1``.
    n_eval_runs : int
        Closed-loop evaluation runs per experiment (paper: 50).
    options : dict
        Overrides of :class:`koopman_place.DesignOptions` (empty: the paper's protocol).
    seeds_per_unit : int
        Seeds trained together in one task unit (see the module docstring).
    description : str
    """

    name: str
    n_seeds: int
    n_eval_runs: int = 50
    options: dict = dataclasses.field(default_factory=dict)
    seeds_per_unit: int = 5
    description: str = ""

    def design_options(self):
        """The resolved :class:`DesignOptions` (defaults filled in)."""
        from .design import DesignOptions
        return DesignOptions.from_kwargs(**self.options)

    def replace(self, **changes):
        """A copy with `changes`; ``options`` entries are merged into the current ones."""
        if "options" in changes:
            changes["options"] = {**self.options, **changes["options"]}
        new = dataclasses.replace(self, **changes)
        new.design_options()          # validates option names
        return new


PROFILES = {
    "paper": Profile("paper", n_seeds=10, n_eval_runs=50, options={}, seeds_per_unit=5,
                     description="The paper's protocol (Table 1): 10 seeds, DesignOptions "
                                 "defaults, 50 evaluation runs."),
    "quick": Profile("quick", n_seeds=5, n_eval_runs=50,
                     options={"max_epochs": 600, "patience": 300, "n_sequences": 40,
                              "pretrain_epochs": 60, "pretrain_patience": 10},
                     seeds_per_unit=5,
                     description="<= 10 min on 2 cores: 5 seeds, <= 600 epochs (patience 300), "
                                 "40 identification sequences, 60 SN epochs."),
    "smoke": Profile("smoke", n_seeds=2, n_eval_runs=5,
                     options={"max_epochs": 5, "patience": 5, "eval_every": 5, "T": 50,
                              "n_validation": 5, "n_sequences": 5, "pretrain_epochs": 2,
                              "pretrain_patience": 2},
                     seeds_per_unit=2,
                     description="Plumbing check (tests): tiny budgets, meaningless numbers."),
}


def get_profile(profile):
    """A :class:`Profile` from its name, or the profile itself."""
    if isinstance(profile, Profile):
        return profile
    try:
        return PROFILES[profile]
    except KeyError:
        raise ValueError(f"unknown profile {profile!r}; known profiles are "
                         f"{sorted(PROFILES)}") from None


# --------------------------------------------------------------- run specs

def eval_seed(seed):
    """Evaluation seed of experiment `seed`: ``EVAL_SEED_OFFSET + seed`` (paired across methods)."""
    return EVAL_SEED_OFFSET + int(seed)


def target_poles(abs_lambda, arg_lambda):
    """The K = 2 pole set ``[lambda, conj(lambda)]`` of a target (``[1, 1]`` for lambda = 1)."""
    lam = abs_lambda * np.exp(1j * arg_lambda)
    return np.array([lam, np.conj(lam)])


def _canonical(obj):
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_config(system, target, method, seed, profile):
    """The canonical configuration of one run: what its id hashes.

    The poles are not part of it (they follow from the target, and their last
    digit could differ between platforms), nor is the profile's name: two
    profiles with the same settings share results.
    """
    from .design import METHODS
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    profile = get_profile(profile)
    opts = profile.design_options().to_json()
    for key in ("progress", "callback"):
        opts.pop(key, None)
    abs_lambda, arg_lambda = (float(v) for v in target)
    return {"schema": _SCHEMA, "system": str(system),
            "target": {"abs": abs_lambda, "arg": arg_lambda}, "method": method,
            "seed": int(seed),
            "evaluation": {"n_runs": int(profile.n_eval_runs), "seed": eval_seed(seed)},
            "options": opts}


def run_id(config):
    """Deterministic file id of a run: readable prefix plus a hash of its canonical config."""
    digest = hashlib.sha256(_canonical(config).encode()).hexdigest()[:16]
    t = config["target"]
    return (f"{config['system']}-{config['method']}-r{t['abs']:.2f}-a{t['arg']:.2f}"
            f"-s{config['seed']}-{digest}")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of the sweep: ``(system, target, method, seed)`` under a profile."""

    system: str
    abs_lambda: float
    arg_lambda: float
    method: str
    seed: int
    profile: str
    config: dict
    run_id: str

    @property
    def poles(self):
        return target_poles(self.abs_lambda, self.arg_lambda)

    @property
    def eval_seed(self):
        return self.config["evaluation"]["seed"]

    @property
    def n_eval_runs(self):
        return self.config["evaluation"]["n_runs"]


@dataclasses.dataclass
class Unit:
    """A task unit: the runs of one (system, method group, seed chunk)."""

    system: str
    methods: tuple
    seeds: tuple
    runs: list
    options: dict
    cost: float = 0.0

    @property
    def name(self):
        seeds = (f"{self.seeds[0]}" if len(self.seeds) == 1
                 else f"{self.seeds[0]}-{self.seeds[-1]}")
        return f"{self.system}/{'+'.join(self.methods)}/seeds {seeds}"


def _check_names(values, known, what):
    values = list(values)
    bad = [v for v in values if v not in known]
    if bad:
        raise ValueError(f"unknown {what} {bad}; known: {list(known)}")
    return values


def plan_runs(profile, systems=None, methods=None, targets=None, seeds=None):
    """Every run of a sweep, as :class:`RunSpec` (system, target, method, seed order).

    Parameters
    ----------
    profile : str or Profile
    systems : sequence of str, optional
        Default: the four paper systems.
    methods : sequence of str, optional
        Default: all four methods.
    targets : sequence of (abs, arg), optional
        Default: :data:`TARGETS`.
    seeds : sequence of int, optional
        Default: ``range(profile.n_seeds)``.
    """
    import systems as _systems
    from .design import METHODS
    profile = get_profile(profile)
    systems = _check_names(systems or list(_systems.SYSTEMS), _systems.SYSTEMS, "systems")
    methods = _check_names(methods or list(METHODS), METHODS, "methods")
    targets = [tuple(float(v) for v in t) for t in (targets or TARGETS)]
    seeds = [int(s) for s in (range(profile.n_seeds) if seeds is None else seeds)]
    runs = []
    for system in systems:
        for target in targets:
            for method in methods:
                for seed in seeds:
                    cfg = run_config(system, target, method, seed, profile)
                    runs.append(RunSpec(system, target[0], target[1], method, seed,
                                        profile.name, cfg, run_id(cfg)))
    return runs


def _run_costs(system, options):
    """Estimated seconds of one run of each method (for ordering units and the ETA).

    Calibrated on one thread of the 2-core development machine: the data
    generation (CVODES) scales with sequences x T, the SN fit with sequences x
    epochs, policy gradient with epochs x T (Rossler's integrator about 1.8x).
    """
    from .design import DesignOptions
    o = DesignOptions.from_kwargs(**options)
    data = 0.35 * (o.n_sequences / 50) * (o.T / 200)
    fit = 0.8 * (o.n_sequences / 50) * (o.pretrain_epochs / 100) * (o.T / 200)
    pg = (o.max_epochs / 1000) * (o.T / 200) * _SYSTEM_COST.get(system, 1.0)
    return {"sl": data, "sn": data + fit, "koopman": 1.6 * pg, "rl": 2.2 * pg}


def plan_units(runs, seeds_per_unit=5):
    """Group runs into task units, largest estimated cost first.

    A unit holds the runs of one system, one method group of
    :data:`METHOD_GROUPS` and up to `seeds_per_unit` seeds (all targets).
    All runs must share one profile's options.
    """
    if seeds_per_unit < 1:
        raise ValueError(f"seeds_per_unit must be at least 1, got {seeds_per_unit}")
    units = []
    by_key = {}
    for r in runs:
        group = next(g for g in METHOD_GROUPS if r.method in g)
        by_key.setdefault((r.system, group), []).append(r)
    for (system, group), group_runs in by_key.items():
        options = group_runs[0].config["options"]
        seeds = sorted({r.seed for r in group_runs})
        for i in range(0, len(seeds), seeds_per_unit):
            chunk = tuple(seeds[i:i + seeds_per_unit])
            unit_runs = [r for r in group_runs if r.seed in chunk]
            methods = tuple(m for m in group if any(r.method == m for r in unit_runs))
            opts = _design_kwargs(options)
            cost = _run_costs(system, opts)
            units.append(Unit(system, methods, chunk, unit_runs, opts,
                              sum(cost[r.method] for r in unit_runs)))
    units.sort(key=lambda u: -u.cost)
    return units


def _design_kwargs(options_json):
    """DesignOptions keyword arguments from the JSON form of a run config."""
    kw = dict(options_json)
    for key in ("rl_hidden", "loss_weights"):
        if key in kw and kw[key] is not None:
            kw[key] = tuple(kw[key])
    if kw.get("extra_poles") is not None:
        kw["extra_poles"] = [complex(a, b) for a, b in kw["extra_poles"]]
    return kw


# ------------------------------------------------------- atomic file I/O

def _host_tag():
    return hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]


def _fsync_dir(folder):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path, data):
    """Write `data` (bytes or str) to `path` atomically and durably.

    A temporary file in the same folder is written, fsynced and renamed over
    `path` (:func:`os.replace`), then the folder is fsynced: a reader sees
    the old file or the complete new one, never a part.
    """
    if isinstance(data, str):
        data = data.encode()
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f"{_TMP_PREFIX}{os.getpid()}.{_host_tag()}.",
                               suffix=_TMP_SUFFIX, dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)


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


# ------------------------------------------------------ provenance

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


# ------------------------------------------------------------ the worker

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
            "sn_best_epoch", "sn_validation_loss", "sn_wall_time", "batch_wall_time")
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


def _base_record(run, unit_name):
    env = environment_info()
    return {"id": run.run_id, "config": run.config, "profile": run.profile,
            "system": run.system, "method": run.method, "seed": run.seed,
            "target": {"abs": run.abs_lambda, "arg": run.arg_lambda,
                       "poles": [[p.real, p.imag] for p in run.poles]},
            "unit": unit_name, "host": socket.gethostname(), "pid": os.getpid(),
            "finished_at": _now(), "versions": env["versions"], "git_commit": env["git"]["commit"],
            "git_dirty": env["git"]["dirty"], "machine": env["machine"]}


def _failed_record(run, unit_name, stage, exc_text):
    rec = _base_record(run, unit_name)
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


def run_unit(unit, out=None, *, save_seed=0, on_record=None, return_controllers=False,
             parent_pid=None):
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

    Returns
    -------
    list of (dict, bytes or None)
        The records, and the controller bytes when asked for.
    """
    import torch

    from .design import design_many
    _watch_parent(parent_pid)
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    results = []
    try:
        plant = _plant(unit.system)
        sn_fits = {}
        for method in unit.methods:
            runs = [r for r in unit.runs if r.method == method]
            if not runs:
                continue
            t0 = time.perf_counter()
            try:
                ctrls = design_many(plant, [(r.poles, r.seed) for r in runs], method,
                                    sn_fits=sn_fits if method in ("sn", "koopman") else None,
                                    **unit.options)
            except Exception:
                tb = traceback.format_exc()
                for r in runs:
                    results.append(_emit(out, _failed_record(r, unit.name, "design", tb), None,
                                         on_record, return_controllers))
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
                    err = np.asarray(ctrl.evaluate(n_runs=r.n_eval_runs, seed=r.eval_seed,
                                                   per_run=True), dtype=float)
                    blob = _controller_bytes(ctrl) if r.seed == save_seed else None
                except Exception:
                    results.append(_emit(out, _failed_record(r, unit.name, "evaluation",
                                                             traceback.format_exc()),
                                         None, on_record, return_controllers))
                    continue
                eval_wall = time.perf_counter() - t1
                rec = _base_record(r, unit.name)
                # The batch's wall time shared equally: info["wall_time"] is not
                # computed the same way by every method.
                design_share = design_wall / len(runs)
                rec.update(status="ok", mae_runs=err, mae=float(np.mean(err)),
                           mae_std=float(np.std(err)),
                           wall_time=design_share + eval_wall,
                           design_wall_time=design_share, eval_wall_time=eval_wall,
                           batch_size=len(runs), batch_wall_time=design_wall,
                           sn_fit_reused=reused if method == "koopman" else None,
                           training=_training_summary(ctrl))
                results.append(_emit(out, rec, blob, on_record, return_controllers))
    finally:
        torch.set_num_threads(n_threads)
    return results


def _emit(out, record, blob, on_record, return_controllers):
    record = _json_safe(record)
    if out is not None:
        _store(out, record, blob)
    elif blob is not None:
        record["controller"] = os.path.join(_CONTROLLERS, record["id"] + ".npz")
    if on_record is not None:
        on_record(record)
    return record, (blob if return_controllers else None)


# ------------------------------------------------------------- reporting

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
    wall_time : float
        Seconds of this call.
    """

    out: str
    n_planned: int
    n_skipped: int
    n_ok: int = 0
    n_failed: int = 0
    n_lost: int = 0
    wall_time: float = 0.0
    errors: list = dataclasses.field(default_factory=list)

    @property
    def complete(self):
        return self.n_lost == 0 and self.n_failed == 0


class _Progress:
    """Progress bar over runs, plus a log line per run (stderr and ``OUT/sweep.log``)."""

    def __init__(self, out, units, show, log):
        self.out = out
        # Estimated cost of each run: the ETA weighs runs by it, since the
        # costly units are scheduled first and runs arrive in bursts.
        self.cost = {}
        for u in units:
            c = _run_costs(u.system, u.options)
            self.cost.update({r.run_id: c[r.method] for r in u.runs})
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
                    self.record(json.load(fh))
            except (OSError, ValueError):
                pass

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _stored_status(out):
    status = {}
    for rec in read_records(out):
        status[rec.get("id")] = rec.get("status")
    return status


def _update_manifest(out, profile, selection, session):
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


class _InProcess:
    """Executor stand-in for workers=1: runs a unit when its result is asked for."""

    def __init__(self, progress):
        self.progress = progress

    def submit(self, fn, unit, *args, **kwargs):
        return _Deferred(functools.partial(fn, unit, *args, on_record=self.progress.record,
                                           **kwargs))

    def shutdown(self):
        pass


class _Deferred:
    def __init__(self, call):
        self.call = call

    def done(self):
        return True

    def result(self):
        return self.call()


def _local_pool(workers):
    from joblib.externals.loky import get_reusable_executor
    one = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    return get_reusable_executor(max_workers=workers, env=one, reuse=False, timeout=60)


class _LokyEngine:
    def __init__(self, workers):
        self.pool = _local_pool(workers)

    def submit(self, fn, unit, *args, **kwargs):
        return self.pool.submit(fn, unit, *args, parent_pid=os.getpid(), **kwargs)

    def shutdown(self, kill=False):
        self.pool.shutdown(wait=not kill, kill_workers=kill)


class _DaskEngine:
    def __init__(self, address, workers):
        try:
            import distributed
        except ImportError as exc:          # pragma: no cover - depends on the environment
            raise ImportError("engine='dask' needs the distributed package: "
                              "pip install koopman_place[dask]") from exc
        self.cluster = None
        if address is None:
            self.cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1,
                                                    processes=True, dashboard_address=None)
            address = self.cluster.scheduler_address
        self.client = distributed.Client(address)

    def submit(self, fn, unit, *args, **kwargs):
        return self.client.submit(fn, unit, *args, pure=False, priority=int(unit.cost * 1000),
                                  **kwargs)

    def shutdown(self, kill=False):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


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
    """
    t_start = time.perf_counter()
    out = os.path.abspath(os.fspath(out))
    profile = get_profile(profile)
    changes = {}
    if n_seeds is not None:
        changes["n_seeds"] = int(n_seeds)
    if options:
        changes["options"] = dict(options)
    if n_eval_runs is not None:
        changes["n_eval_runs"] = int(n_eval_runs)
    if seeds_per_unit is not None:
        changes["seeds_per_unit"] = int(seeds_per_unit)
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
    units = plan_units(pending, profile.seeds_per_unit)
    if workers is None:
        workers = max(1, min(os.cpu_count() or 1, len(units)))
    selection = {"systems": sorted({r.system for r in runs}, key=[r.system for r in runs].index),
                 "methods": sorted({r.method for r in runs}, key=[r.method for r in runs].index),
                 "targets": sorted({(r.abs_lambda, r.arg_lambda) for r in runs},
                                   key=[(r.abs_lambda, r.arg_lambda) for r in runs].index),
                 "seeds": sorted({r.seed for r in runs})}
    env = environment_info()
    session = {"session_id": f"{_now()}-{os.getpid()}", "command": command, "started": _now(),
               "engine": engine, "address": address, "workers": workers,
               "host": socket.gethostname(),
               "machine": env["machine"], "versions": env["versions"], "git": env["git"],
               "load_average_start": _loadavg(), "n_planned": len(runs),
               "n_skipped": report.n_skipped, "n_pending": len(pending), "n_units": len(units),
               "status": "running", "wall_time": 0.0}
    _update_manifest(out, profile, selection, session)

    prog = _Progress(out, units, progress and bool(pending), log)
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
                                       return_controllers=not shared_dir): u for u in units}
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
                        prog.record(rec)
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
        prog.poll()
        prog.close()
        report.n_ok, report.n_failed = prog.n_ok, prog.n_failed
        report.wall_time = time.perf_counter() - t_start
        session.update(status=status, finished=_now(), wall_time=report.wall_time,
                       load_average_end=_loadavg(), n_ok=report.n_ok, n_failed=report.n_failed,
                       n_lost=report.n_lost)
        try:
            _update_manifest(out, profile, selection, session)
        except Exception:              # pragma: no cover
            pass
    return report


def _hms(seconds):
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def _loadavg():
    try:
        return list(os.getloadavg())
    except (OSError, AttributeError):
        return None
