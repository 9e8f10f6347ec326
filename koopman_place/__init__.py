"""koopman_place: data-driven pole placement for nonlinear systems through Koopman invariant subspaces.

Implements Iwata & Kawahara, *Data-driven End-to-end Learning of Pole
Placement Control for Nonlinear Dynamics via Koopman Invariant Subspaces*:
a policy ``u = -F(A, B) psi(y)`` with ``F`` from Ackermann's formula
(from the Sylvester placement :func:`place` for several inputs),
pretrained by Koopman-autoencoder identification and trained end to end by
policy gradient, so that the eigenvalues Hankel DMD measures on the
controlled nonlinear plant approach the target poles.
"""

from .acker import ControllabilityError, acker, acker_np
from . import koopman as _koopman  # noqa: F401  (registers the proposed method)
from .controller import PolePlacementController, load_controller
from .design import design_many, design_pole_placement
from .options import DesignOptions
from .registry import MethodSpec, available_methods, get_method, register_method
from .place import gain_parameters, place, place_np, robust_gain_parameters
from .dmd import eigenvalue_error, hankel_dmd_eigvals
from .engine import TrainConfig, TrainResult, evaluate_policies, train_policy_gradient
from .identification import (AutoencoderConfig, fit_koopman_autoencoder, fit_linear_model,
                             identification_data, identify_sn)
from .plots import (PoleMapData, RootLocusData, pole_map, pole_map_plot, pzmap, response_plot,
                    rlocus, root_locus, root_locus_map, root_locus_plot)
from .simulator import FastSimulator
from .specs import PoleSpec, poles_from_spec, spec_from_poles

__version__ = "0.1.0"

__all__ = ["acker", "acker_np", "place", "place_np", "robust_gain_parameters", "gain_parameters",
           "ControllabilityError", "hankel_dmd_eigvals",
           "eigenvalue_error",
           "design_pole_placement", "design_many", "PolePlacementController", "DesignOptions",
           "load_controller", "available_methods", "get_method", "register_method", "MethodSpec",
           "identify_sn", "identification_data", "TrainConfig", "TrainResult",
           "train_policy_gradient", "evaluate_policies", "fit_linear_model",
           "fit_koopman_autoencoder", "AutoencoderConfig", "FastSimulator",
           "poles_from_spec", "spec_from_poles", "PoleSpec", "pole_map", "pole_map_plot", "pzmap",
           "root_locus_map", "root_locus_plot", "root_locus", "rlocus", "response_plot",
           "PoleMapData", "RootLocusData"]
