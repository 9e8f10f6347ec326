"""Sweep profiles (paper, quick, smoke), the paper's targets and the seed pairing."""

import dataclasses





__all__ = ['EVAL_SEED_OFFSET', 'METHOD_GROUPS', 'MULTI_INPUT_TARGETS', 'PROFILES', 'Profile', 'TARGETS', 'get_profile']


#: The paper's six targets as ``(|lambda|, arg lambda)``; the poles are ``{lambda, conj(lambda)}``.
TARGETS = ((1.0, 0.0), (1.0, 0.1), (1.0, 0.2), (1.0, 0.3), (0.96, 0.2), (0.92, 0.2))

#: The 4-pole targets of the multi-input sweep, as ``(abs1, arg1, abs2, arg2)``.
MULTI_INPUT_TARGETS = ((0.96, 0.2, 0.92, 0.1), (1.0, 0.2, 0.96, 0.1), (0.92, 0.3, 0.9, 0.2))


#: Methods run together in one unit, in this order (koopman reuses the SN fits of sn).
METHOD_GROUPS = (("sl", "linearize"), ("sn", "koopman", "pathwise"), ("rl",), ("rl-pathwise",))

#: Evaluation seed of experiment ``s``: ``EVAL_SEED_OFFSET + s``, for every method and target.
EVAL_SEED_OFFSET = 10_000

# Cost of policy-gradient training relative to the other systems: Rossler's
# integrator (40 RK4 substeps, D = 3) makes its epochs about 1.8 times dearer.
_SYSTEM_COST = {"rossler": 1.8}
_SCHEMA = 1
_RUNS = "runs"
_CONTROLLERS = "controllers"
_MANIFEST = "sweep.json"
_CLAIMS = "claims"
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
    systems : tuple of str, optional
        Systems of the sweep (default: :data:`PAPER_SYSTEMS`).
    targets : tuple of tuple, optional
        Targets ``(abs, arg)`` or ``(abs1, arg1, abs2, arg2, ...)`` (default: :data:`TARGETS`).
    """

    name: str
    n_seeds: int
    n_eval_runs: int = 50
    options: dict = dataclasses.field(default_factory=dict)
    seeds_per_unit: int = 5
    description: str = ""
    systems: tuple = None
    targets: tuple = None

    def __post_init__(self):
        from .._validation import as_positive_int
        as_positive_int(self.n_seeds, "n_seeds")
        as_positive_int(self.n_eval_runs, "n_eval_runs")
        as_positive_int(self.seeds_per_unit, "seeds_per_unit")
        if not isinstance(self.options, dict):
            raise TypeError(f"options must be a dict, got {type(self.options).__name__}")

    def design_options(self):
        """The resolved :class:`DesignOptions` (defaults filled in)."""
        from ..options import DesignOptions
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
    "paper-one-to-one": Profile(
        "paper-one-to-one", n_seeds=10, n_eval_runs=50, options={"matching": "one-to-one"},
        seeds_per_unit=5,
        description="The paper's protocol with the one-to-one eigenvalue error in the reward, the "
                    "validation and the evaluation (matching='one-to-one')."),
    "multi": Profile(
        "multi", n_seeds=10, n_eval_runs=50, options={}, seeds_per_unit=5,
        systems=("coupled_oscillators",), targets=MULTI_INPUT_TARGETS,
        description="Two-input plant (coupled Van der Pol oscillators, one actuator each), "
                    "three 4-pole targets, 10 seeds, the paper's protocol otherwise."),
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
