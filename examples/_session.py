"""Plumbing shared by the example scripts: training budget, output folder, figure display.

Environment:

- ``KOOPMAN_PLACE_EXAMPLE_BUDGET``: ``small`` (a few seconds, for smoke
  tests), ``moderate`` (default, about a minute: the paper's SN pretraining
  and up to 2,000 policy-gradient epochs) or ``paper`` (the full protocol,
  up to 10,000 epochs: a few minutes).
- ``KOOPMAN_PLACE_EXAMPLE_OUT``: folder for the PNGs (default ``examples/out``).
- ``SHOW=1`` opens the figures; by default they are only saved.
"""

import os
import pathlib

import matplotlib
import torch

BUDGETS = {
    "small": dict(max_epochs=50, eval_every=10, patience=50, pretrain_epochs=5, n_sequences=20),
    "moderate": dict(max_epochs=2000, patience=1000),
    "paper": dict(),
}


def example_setup():
    """Read the environment; return ``(budget, design options, output folder, show)``."""
    show = os.environ.get("SHOW", "0") == "1"
    if not show:
        matplotlib.use("Agg")      # before pyplot is imported: never block in CI
    torch.set_num_threads(1)
    budget = os.environ.get("KOOPMAN_PLACE_EXAMPLE_BUDGET", "moderate")
    if budget not in BUDGETS:
        raise SystemExit(f"KOOPMAN_PLACE_EXAMPLE_BUDGET must be one of {sorted(BUDGETS)}, "
                         f"got {budget!r}")
    out = pathlib.Path(os.environ.get("KOOPMAN_PLACE_EXAMPLE_OUT",
                                      pathlib.Path(__file__).resolve().parent / "out"))
    out.mkdir(parents=True, exist_ok=True)
    return budget, BUDGETS[budget], out, show
