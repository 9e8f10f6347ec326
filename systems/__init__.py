"""Controlled nonlinear systems, defined with CasADi and simulated with CVODES.

This package knows nothing of learning: it defines plants, their bounds and
their measurement noise, and simulates them open and closed loop.
"""

from .core import ControlSystem, SimulationError
from .library import (PAPER_SYSTEMS, SYSTEMS, coupled_oscillators, duffing, fitzhugh_nagumo,
                      paper_systems, rossler, vanderpol)

__all__ = ["ControlSystem", "SimulationError", "vanderpol", "fitzhugh_nagumo", "duffing", "rossler",
           "coupled_oscillators", "paper_systems", "SYSTEMS", "PAPER_SYSTEMS", "get_system"]


def get_system(name, **kwargs):
    """Build a named system: a key of :data:`SYSTEMS` (the paper's four and ``"coupled_oscillators"``)."""
    try:
        make = SYSTEMS[name]
    except KeyError:
        raise ValueError(f"unknown system {name!r}; known systems are {sorted(SYSTEMS)}") from None
    return make(**kwargs)
