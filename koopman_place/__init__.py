"""koopman_place: data-driven pole placement for nonlinear systems through Koopman invariant subspaces."""

from .acker import ControllabilityError, acker, acker_np
from .dmd import eigenvalue_error, hankel_dmd_eigvals

__version__ = "0.1.0"

__all__ = ["acker", "acker_np", "ControllabilityError", "hankel_dmd_eigvals", "eigenvalue_error"]
