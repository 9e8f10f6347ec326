"""The paper's comparison methods, composed from the core's pieces.

- :mod:`baselines.sl`: least-squares linear identification, then Ackermann, fixed.
- :mod:`baselines.sn`: Koopman-autoencoder identification, then Ackermann, fixed.
- :mod:`baselines.rl`: model-free REINFORCE with a plain MLP policy.

Use them through ``koopman_place.design_pole_placement(system, poles, method=...)``.
"""

from .rl import design_rl
from .sl import design_sl
from .sn import wrap_sn

__all__ = ["design_sl", "wrap_sn", "design_rl"]
