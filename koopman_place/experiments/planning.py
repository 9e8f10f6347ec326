"""Planning a sweep: run configurations, their ids, and task units balanced over workers."""

import dataclasses
import hashlib
import json

import numpy as np
from systems import PAPER_SYSTEMS


from .profiles import EVAL_SEED_OFFSET, METHOD_GROUPS, TARGETS, _SCHEMA, _SYSTEM_COST, get_profile

__all__ = ['RunSpec', 'Unit', 'eval_seed', 'plan_runs', 'plan_units', 'run_config', 'run_id', 'target_poles']


def eval_seed(seed):
    """Evaluation seed of experiment `seed`: ``EVAL_SEED_OFFSET + seed`` (paired across methods)."""
    return EVAL_SEED_OFFSET + int(seed)


def target_poles(abs_lambda, arg_lambda, *more):
    """The pole set of a target: ``[lambda, conj(lambda)]`` (``[1, 1]`` for lambda = 1).

    A target of several pairs, ``(abs1, arg1, abs2, arg2, ...)`` (the
    multi-input sweep), gives the union of their conjugate pairs.
    """
    values = (abs_lambda, arg_lambda) + tuple(more)
    if len(values) % 2:
        raise ValueError(f"a target is (abs, arg) pairs, got {values}")
    out = []
    for a, g in zip(values[::2], values[1::2]):
        lam = a * np.exp(1j * g)
        out += [lam, np.conj(lam)]
    return np.array(out)


def _canonical(obj):
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_config(system, target, method, seed, profile):
    """The canonical configuration of one run: what its id hashes.

    The poles are not part of it (they follow from the target, and their last
    digit could differ between platforms), nor is the profile's name: two
    profiles with the same settings share results.
    """
    from ..registry import available_methods
    METHODS = available_methods()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    profile = get_profile(profile)
    opts = profile.design_options().to_json()
    for key in ("progress", "callback"):
        opts.pop(key, None)
    values = [float(v) for v in target]
    if len(values) < 2 or len(values) % 2:
        raise ValueError(f"target must be (abs, arg) or (abs1, arg1, abs2, arg2, ...), got {target}")
    t = {"abs": values[0], "arg": values[1]}
    if len(values) > 2:
        t["more"] = values[2:]
    return {"schema": _SCHEMA, "system": str(system), "target": t, "method": method,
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
    more: tuple = ()

    @property
    def poles(self):
        return target_poles(self.abs_lambda, self.arg_lambda, *self.more)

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
        Default: the profile's systems, else the four paper systems.
    methods : sequence of str, optional
        Default: every registered method.
    targets : sequence of (abs, arg) or (abs1, arg1, abs2, arg2, ...), optional
        Default: the profile's targets, else :data:`TARGETS`.
    seeds : sequence of int, optional
        Default: ``range(profile.n_seeds)``.
    """
    import systems as _systems
    from ..registry import available_methods
    METHODS = available_methods()
    profile = get_profile(profile)
    systems = _check_names(systems or list(profile.systems or PAPER_SYSTEMS), _systems.SYSTEMS,
                           "systems")
    methods = _check_names(methods or list(METHODS), METHODS, "methods")
    targets = [tuple(float(v) for v in t) for t in (targets or profile.targets or TARGETS)]
    seeds = [int(s) for s in (range(profile.n_seeds) if seeds is None else seeds)]
    runs = []
    for system in systems:
        for target in targets:
            for method in methods:
                for seed in seeds:
                    cfg = run_config(system, target, method, seed, profile)
                    runs.append(RunSpec(system, target[0], target[1], method, seed,
                                        profile.name, cfg, run_id(cfg), target[2:]))
    return runs


def _run_costs(system, options):
    """Estimated seconds of one run of each method (for ordering units and the ETA).

    Calibrated on one thread of the 2-core development machine: the data
    generation (CVODES) scales with sequences x T, the SN fit with sequences x
    epochs, policy gradient with epochs x T (Rossler's integrator about 1.8x).
    """
    from ..options import DesignOptions
    o = DesignOptions.from_kwargs(**options)
    data = 0.35 * (o.n_sequences / 50) * (o.T / 200)
    fit = 0.8 * (o.n_sequences / 50) * (o.pretrain_epochs / 100) * (o.T / 200)
    pg = (o.max_epochs / 1000) * (o.T / 200) * _SYSTEM_COST.get(system, 1.0)
    # Pathwise training: at most pathwise_steps steps of about 4 REINFORCE epochs each.
    pw = 4 * (o.pathwise_steps / 1000) * (o.T / 200) * _SYSTEM_COST.get(system, 1.0)
    costs = {"sl": data, "linearize": 0.05, "sn": data + fit, "koopman": 1.6 * pg, "rl": 2.2 * pg,
             "pathwise": pw, "rl-pathwise": pw}
    return costs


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
        group = next((g for g in METHOD_GROUPS if r.method in g), (r.method,))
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
                              sum(cost.get(r.method, 1.0) for r in unit_runs)))
    units.sort(key=lambda u: -u.cost)
    return units


def _design_kwargs(options_json):
    """DesignOptions keyword arguments from the JSON form of a run config."""
    kw = dict(options_json)
    for key in ("rl_hidden", "loss_weights", "init_bandwidths", "init_gain_scales"):
        if key in kw and kw[key] is not None:
            kw[key] = tuple(kw[key])
    if kw.get("extra_poles") is not None:
        kw["extra_poles"] = [complex(a, b) for a, b in kw["extra_poles"]]
    return kw
