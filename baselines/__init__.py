"""The comparison methods, composed from the core's pieces.

- :mod:`baselines.sl`: least-squares linear identification, then Ackermann, fixed.
- :mod:`baselines.sn`: Koopman-autoencoder identification, then Ackermann, fixed.
- :mod:`baselines.rl`: model-free REINFORCE with a plain MLP policy.
- :mod:`baselines.linearize`: the textbook design (linearise, discretise, place); needs the equations.

Each module registers its method in :mod:`koopman_place.registry` (the package
metadata lists them as ``koopman_place.methods`` entry points, so
``koopman_place.design_pole_placement(system, poles, method="sl")`` finds them
without importing this package).
"""

from .linearize import design_linearize
from .rl import design_rl
from .sl import design_sl
from .sn import design_sn

__all__ = ["design_sl", "design_sn", "design_rl", "design_linearize"]
