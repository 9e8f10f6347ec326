"""Options of :func:`koopman_place.design_pole_placement`; the defaults are the paper's protocol."""

import dataclasses

import numpy as np

from .engine import TrainConfig
from .identification import AutoencoderConfig

__all__ = ["DesignOptions"]


@dataclasses.dataclass
class DesignOptions:
    """Options of :func:`design_pole_placement`; the defaults are the paper's protocol.

    Attributes
    ----------
    max_epochs : int
        Policy-gradient epochs at most (koopman, rl). Paper: 10,000.
    batch_size : int
        Closed-loop runs per epoch. Paper: 10.
    lr : float
        Adam learning rate of the policy gradient. Paper: 1e-3.
    gamma : float
        Discount factor. Paper: 0.99.
    sigma : float or None
        Exploration std; None gives the paper's ``sigma^2`` = half the control
        bound width.
    T : int
        Samples per run, in training and evaluation. Paper: 200.
    delay : int
        Hankel DMD delay. Paper: 5.
    n_validation : int
        Fixed validation runs for early stopping (our choice: 20).
    eval_every : int
        Epochs between validations (our choice: 20).
    patience : int
        Epochs without validation improvement before stopping (our choice: 2,000).
    max_cond : float
        Ackermann steps with a worse-conditioned controllability matrix are skipped.
    n_sequences : int
        Random-control sequences of the SL / SN identification data. Paper: 100.
    pretrain_epochs : int
        Maximum epochs of the SN autoencoder fit (our choice: 200).
    pretrain_patience : int
        Early-stopping patience of the SN fit, in epochs (our choice: 20).
    sn_batch_size : int
        Windows per Adam step of the SN fit (our choice: 128).
    hidden : int
        Hidden width of psi, decoder and the RL policy. Paper: 8.
    rl_hidden : tuple of int
        Hidden widths of the RL policy. Paper: (8, 2).
    horizon : int
        SN prediction horizon L. Paper: 4.
    loss_weights : tuple of float
        SN weights of (reconstruction, latent prediction, measurement prediction)
        errors (our choice: (1, 1, 1)).
    extra_poles : sequence of complex or None
        SL only: poles added to the target set when the measurement has more
        dimensions than there are targets. None: a real pole at 0.5 max|lambda|
        for each missing one (decision D6 of the README).
    matching : {"nearest", "one-to-one"}
        Pole matching of the eigenvalue error, in the reward, the validation
        and :meth:`PolePlacementController.evaluate`. "nearest" is the paper's.
    init : {"select", "sn", "local", "sl"}
        Start of the proposed method (decision D12 of the README): "select"
        (our default) runs the SN fit and the data-driven linear starts
        (global least squares and local models around an operating point
        estimated from the data) on the validation runs and keeps the best;
        "sn" is the paper's SN pretraining alone.
    init_bandwidths : tuple of float
        Kernel widths (in data standard deviations) of the local linear
        starts (our choice: (0.25, 0.5, 1.0)).
    restarts : int
        When training makes no progress on its start, train again from the
        next-best start, this many times at most (our choice: 1).
    pathwise_lr : float
        Adam learning rate of the pathwise methods (our choice: 1e-3).
    pathwise_steps : int
        Gradient steps at most of the pathwise methods (our choice: 200).
    pathwise_eval_every, pathwise_patience : int
        Validation interval and patience of the pathwise methods, in steps
        (our choice: 5 and 50).
    operating_point : None, str or (array_like, array_like)
        Linearisation design only: ``(x_e, u_e)``, a rule (``"auto"``,
        ``"origin"``, ``"natural"``), or None for decision D9 of the README.
    data_integrator : {"fast", "cvodes"}
        Integrator of the SL / SN identification data: the compiled RK4 path
        (our choice, decision D11) or the CVODES reference.
    progress : bool or None
        Show a progress bar with an ETA during training; None (default):
        only when standard error is a terminal.
    callback : callable or None
        Per-epoch hook of the policy-gradient engine (see
        :func:`koopman_place.engine.train_policy_gradient`).
    """

    max_epochs: int = 10_000
    batch_size: int = 10
    lr: float = 1e-3
    gamma: float = 0.99
    sigma: object = None
    T: int = 200
    delay: int = 5
    n_validation: int = 20
    eval_every: int = 20
    patience: int = 2_000
    max_cond: float = 1e8
    n_sequences: int = 100
    pretrain_epochs: int = 200
    pretrain_patience: int = 20
    sn_batch_size: int = 128
    hidden: int = 8
    rl_hidden: tuple = (8, 2)
    horizon: int = 4
    loss_weights: tuple = (1.0, 1.0, 1.0)
    extra_poles: object = None
    matching: str = "nearest"
    init: str = "select"
    init_bandwidths: tuple = (0.25, 0.5, 1.0)
    restarts: int = 1
    pathwise_lr: float = 1e-3
    pathwise_steps: int = 200
    pathwise_eval_every: int = 5
    pathwise_patience: int = 50
    operating_point: object = None
    data_integrator: str = "fast"
    progress: object = None
    callback: object = None

    @classmethod
    def from_kwargs(cls, **kwargs):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise TypeError(f"design_pole_placement() got unexpected keyword argument(s) "
                            f"{unknown}; valid options are {sorted(names)}")
        return cls(**kwargs)

    def train_config(self):
        return TrainConfig(max_epochs=self.max_epochs, batch_size=self.batch_size, lr=self.lr,
                           gamma=self.gamma, sigma=self.sigma, T=self.T, delay=self.delay,
                           eval_every=self.eval_every, patience=self.patience,
                           n_validation=self.n_validation, max_cond=self.max_cond,
                           progress=self.progress, matching=self.matching)

    def autoencoder_config(self, K):
        return AutoencoderConfig(K=K, hidden=self.hidden, horizon=self.horizon,
                                 weights=tuple(self.loss_weights), max_epochs=self.pretrain_epochs,
                                 patience=self.pretrain_patience, batch_size=self.sn_batch_size)

    def to_json(self):
        d = dataclasses.asdict(self)
        d["callback"] = None
        if d["extra_poles"] is not None:
            d["extra_poles"] = [[complex(p).real, complex(p).imag] for p in d["extra_poles"]]
        op = d["operating_point"]
        if op is not None and not isinstance(op, str):
            d["operating_point"] = [np.asarray(v, dtype=float).ravel().tolist() for v in op]
        return d
