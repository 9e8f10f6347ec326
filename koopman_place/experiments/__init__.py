"""Experiments: the Table 1 sweep (resumable, local or on Dask), its tables and its figures.

- :mod:`~koopman_place.experiments.profiles`: the paper, quick and smoke profiles, the targets.
- :mod:`~koopman_place.experiments.planning`: run configurations, ids and task units.
- :mod:`~koopman_place.experiments.store`: atomic record files and the manifest.
- :mod:`~koopman_place.experiments.provenance`: git commit, versions, machine.
- :mod:`~koopman_place.experiments.worker`: one task unit, designed and evaluated.
- :mod:`~koopman_place.experiments.executors`: in process, local pool, Dask.
- :mod:`~koopman_place.experiments.progress`: run lines, the report, the progress display.
- :mod:`~koopman_place.experiments.sweep`: :func:`run_sweep`, the driver.
- :mod:`~koopman_place.experiments.tables`, :mod:`~koopman_place.experiments.figures`.
"""

from .planning import (RunSpec, Unit, eval_seed, plan_runs, plan_units, run_config, run_id,
                       target_poles)
from .profiles import EVAL_SEED_OFFSET, METHOD_GROUPS, PROFILES, TARGETS, Profile, get_profile
from .progress import SweepReport, format_run_line
from .provenance import environment_info
from .store import clean_stale_temp_files, read_manifest, read_records, write_atomic
from .sweep import run_sweep
from .worker import run_unit

__all__ = ["Profile", "PROFILES", "TARGETS", "METHOD_GROUPS", "EVAL_SEED_OFFSET", "RunSpec", "Unit",
           "SweepReport", "get_profile", "eval_seed", "target_poles", "run_config", "run_id",
           "plan_runs", "plan_units", "run_unit", "run_sweep", "read_records", "read_manifest",
           "clean_stale_temp_files", "write_atomic", "format_run_line", "environment_info"]
