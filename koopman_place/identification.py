"""System identification from random-control data: linear least squares and the Koopman autoencoder.

:func:`fit_linear_model` fits ``y[t+1] = A y[t] + B u[t]`` (the SL method).
:func:`fit_koopman_autoencoder` fits an encoder ``psi``, a decoder and a
latent linear model ``g[t+1] = A g[t] + B u[t]`` by reconstruction and
multi-step prediction errors (the SN method, after Takeishi et al. 2017);
the proposed method is pretrained with it, so it lives in the core.
"""

import dataclasses
import numbers

import numpy as np
import torch

from ._validation import as_float_array
from .nn import generator_for, mlp_init
from ._sn_solvers import _train_adam, _train_adam_autograd, _train_adam_segments, _train_bfgs

__all__ = ["fit_linear_model", "AutoencoderConfig", "AutoencoderFit", "fit_koopman_autoencoder",
           "identification_data", "identify_sn"]

# Where an SN fit's training runs (AutoencoderConfig.kernel, DesignOptions.sn_kernel).
SN_KERNELS = ("compiled", "numpy")
# How identification data are simulated (identification_data, DesignOptions.data_integrator,
# a controller's simulate).
DATA_INTEGRATORS = ("fast", "cvodes")


def _check_data(Y, U):
    Y = as_float_array(Y, "Y")
    U = as_float_array(U, "U")
    if Y.ndim == 2:
        Y = Y[None]
    if U.ndim == 2:
        U = U[None]
    if Y.ndim != 3 or U.ndim != 3:
        raise ValueError(f"Y must be (N, T, D) and U (N, T-1, J), got {Y.shape} and {U.shape}")
    if U.shape[:2] != (Y.shape[0], Y.shape[1] - 1):
        raise ValueError(f"U must have shape (N, T-1, J) = ({Y.shape[0]}, {Y.shape[1] - 1}, J) "
                         f"to match Y {Y.shape}, got {U.shape}")
    return Y, U


def fit_linear_model(Y, U):
    """Least-squares fit of ``y[t+1] = A y[t] + B u[t]`` over all runs and steps.

    Parameters
    ----------
    Y : array_like, shape (N, T, D)
    U : array_like, shape (N, T-1, J)

    Returns
    -------
    A : numpy.ndarray, shape (D, D)
    B : numpy.ndarray, shape (D, J)

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> A0, B0 = np.array([[0.9, 0.1], [0.0, 0.8]]), np.array([[0.0], [1.0]])
    >>> U = rng.standard_normal((5, 49, 1)); Y = np.zeros((5, 50, 2))
    >>> for t in range(49): Y[:, t + 1] = Y[:, t] @ A0.T + U[:, t] @ B0.T
    >>> A, B = fit_linear_model(Y, U)
    >>> np.allclose(A, A0) and np.allclose(B, B0)
    True
    """
    Y, U = _check_data(Y, U)
    D, J = Y.shape[2], U.shape[2]
    Z = np.concatenate([Y[:, :-1], U], axis=2).reshape(-1, D + J)
    target = Y[:, 1:].reshape(-1, D)
    if np.linalg.matrix_rank(Z) < D + J:
        raise ValueError("the data do not excite every direction of (y, u): the least-squares "
                         "problem is rank deficient")
    theta, *_ = np.linalg.lstsq(Z, target, rcond=None)
    return theta[:D].T.copy(), theta[D:].T.copy()


_SOLVERS = ("adam", "adam-autograd", "segments", "bfgs")


@dataclasses.dataclass
class AutoencoderConfig:
    """Settings of the Koopman autoencoder (SN) fit.

    The paper gives the architecture and the loss but no training details;
    every setting not marked "paper" is our choice.

    Attributes
    ----------
    K : int
        Latent dimension (paper: 2).
    hidden : int
        Hidden width of encoder and decoder (paper: 8, one hidden layer, ReLU).
    horizon : int
        Prediction steps L of the loss (paper: 4).
    weights : tuple of float
        Weights of (reconstruction, latent prediction, measurement prediction)
        errors. Our choice: (1, 1, 1); the paper does not give them.
    solver : {"adam", "adam-autograd", "segments", "bfgs"}
        ``"adam"`` (default): Adam on minibatches of `batch_size` random
        windows at a constant `lr`, with the loss gradient written out by
        hand (numpy, float64). ``"adam-autograd"``: the same algorithm with
        the gradient from torch autograd (the reference: the two agree to
        rounding, and "adam" is about ten times faster for one fit).
        ``"segments"``: Adam on minibatches of
        `batch_segments` segments of `segment_windows` consecutive windows,
        with the fused loss and a step size decaying (cosine) from `lr` to 0
        over `max_steps` steps; about 12 times faster than
        ``"adam-autograd"`` at the defaults, but
        its held-out loss is 1.5 to 3 times higher. ``"bfgs"``: full-batch
        BFGS, one iteration per epoch, each fit with its own inverse-Hessian
        estimate and line search; it needs about 500 iterations to match
        ``"adam"``. See ``benchmarks/bench_sn_fit.py``.
    lr : float or None
        Adam step size; None: 1e-3 for ``"adam"`` and ``"adam-autograd"`` (as in the rest of the
        paper), 1e-2 (the peak) for ``"segments"``. Not used by ``"bfgs"``.
    batch_size : int
        Windows per step of ``"adam"`` (our choice: 128).
    segment_windows : int
        Windows per segment of ``"segments"`` (our choice: 14, so that a
        sequence of T = 200 splits into 14 segments for L = 4).
    batch_segments : int
        Segments per step of ``"segments"`` (our choice: 32, 448 windows).
    max_steps : int
        Step budget of ``"segments"`` (our choice: 2,000); the cosine
        decays over ``min(max_steps, max_epochs * steps per epoch)``.
    max_epochs : int
        Passes over the training data at most (our choice: 200); for
        ``"bfgs"``, iterations at most.
    patience : int
        Stop a fit after this many epochs without improvement of its
        held-out loss (our choice: 20); the best parameters are kept.
    tol : float
        ``"segments"`` and ``"bfgs"`` also stop a fit whose best held-out
        loss fell by less than this fraction over the last `patience`
        epochs (our choice: 1e-3). 0 turns the rule off.
    validation_fraction : float
        Share of the sequences held out for early stopping (our choice: 0.2).
    kernel : {"compiled", "numpy"}
        How ``"adam"`` computes its minibatch steps (decision D20 of the
        README). ``"compiled"`` (default): a whole epoch (every minibatch's
        loss, gradient and Adam step) in one call of generated C, eight
        windows per vector instruction; it needs a C compiler and falls back to
        ``"numpy"`` without one. ``"numpy"``: the hand-written numpy/torch
        gradient, one call per operation. The two agree to rounding (the
        gradient is summed over the windows in another order), not to the
        last bit. Other solvers ignore it.

    Raises
    ------
    TypeError, ValueError
        On a field of the wrong type or out of range, naming the field.

    Examples
    --------
    >>> AutoencoderConfig().resolved_lr
    0.001
    >>> AutoencoderConfig(solver="segments").resolved_lr
    0.01
    """

    K: int = 2
    hidden: int = 8
    horizon: int = 4
    weights: tuple = (1.0, 1.0, 1.0)
    solver: str = "adam"
    lr: object = None
    batch_size: int = 128
    segment_windows: int = 14
    batch_segments: int = 32
    max_steps: int = 2000
    max_epochs: int = 200
    patience: int = 20
    tol: float = 1e-3
    validation_fraction: float = 0.2
    kernel: str = "compiled"

    @property
    def resolved_lr(self):
        """The step size the solver uses (`lr`, or the solver's default when `lr` is None)."""
        if self.lr is not None:
            return self.lr
        return 1e-3 if self.solver in ("adam", "adam-autograd") else 1e-2

    def __post_init__(self):
        for name in ("K", "hidden", "horizon", "batch_size", "segment_windows", "batch_segments", "max_steps",
                     "max_epochs", "patience"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise TypeError(f"AutoencoderConfig.{name} must be an int, got {value!r}")
            if value < 1:
                raise ValueError(f"AutoencoderConfig.{name} must be >= 1, got {value!r}")
            setattr(self, name, int(value))
        for name in ("lr", "validation_fraction", "tol"):
            value = getattr(self, name)
            if name == "lr" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"AutoencoderConfig.{name} must be a real number, got {value!r}")
            setattr(self, name, float(value))
        if self.lr is not None and not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"AutoencoderConfig.lr must be a positive finite number, got {self.lr!r}")
        if not 0 < self.validation_fraction < 1:
            raise ValueError(f"AutoencoderConfig.validation_fraction must lie in (0, 1), "
                             f"got {self.validation_fraction!r}")
        if not (np.isfinite(self.tol) and self.tol >= 0):
            raise ValueError(f"AutoencoderConfig.tol must be a finite number >= 0, got {self.tol!r}")
        try:
            weights = tuple(self.weights)
        except TypeError:
            raise TypeError(f"AutoencoderConfig.weights must be a sequence of 3 numbers, "
                            f"got {self.weights!r}") from None
        if len(weights) != 3:
            raise ValueError(f"AutoencoderConfig.weights must have 3 entries (reconstruction, "
                             f"latent prediction, measurement prediction), got {len(weights)}")
        if any(isinstance(w, bool) or not isinstance(w, numbers.Real) for w in weights):
            raise TypeError(f"AutoencoderConfig.weights must be real numbers, got {weights!r}")
        weights = tuple(float(w) for w in weights)
        if not all(np.isfinite(w) and w >= 0 for w in weights) or sum(weights) == 0:
            raise ValueError(f"AutoencoderConfig.weights must be finite, >= 0 and not all 0, "
                             f"got {weights!r}")
        self.weights = weights
        if self.kernel not in SN_KERNELS:
            raise ValueError(f"AutoencoderConfig.kernel must be one of {SN_KERNELS}, got {self.kernel!r}")
        if self.solver not in _SOLVERS:
            raise ValueError(f"AutoencoderConfig.solver must be one of {_SOLVERS}, got {self.solver!r}")


@dataclasses.dataclass
class AutoencoderFit:
    """A fitted Koopman autoencoder, batched over ``P`` independent fits.

    The measurement normalisation used during the fit is folded into the
    first encoder layer and the last decoder layer, so ``psi`` acts on raw
    measurements and the decoder returns raw measurements.

    Attributes
    ----------
    psi_layers, decoder_layers : list of (torch.Tensor, torch.Tensor)
        Stacked layers ``(P, out, in)``, ``(P, out)``, detached.
    A : torch.Tensor, shape (P, K, K)
    B : torch.Tensor, shape (P, K, J)
    best_epoch : numpy.ndarray, shape (P,)
    validation_loss : numpy.ndarray, shape (P,)
    history : dict of numpy.ndarray
        ``train_loss`` and ``validation_loss``, shape (P, epochs), epochs
        the longest fit's; NaN after a fit has stopped (solvers ``"adam"``,
        ``"segments"``, ``"bfgs"``).
    """

    psi_layers: list
    decoder_layers: list
    A: torch.Tensor
    B: torch.Tensor
    best_epoch: np.ndarray
    validation_loss: np.ndarray
    history: dict

    def select(self, index):
        """The fits at `index` (sequence of int) as a new AutoencoderFit."""
        idx = torch.as_tensor(np.atleast_1d(index), dtype=torch.long)
        take = lambda layers: [(W[idx].clone(), b[idx].clone()) for W, b in layers]  # noqa: E731
        return AutoencoderFit(take(self.psi_layers), take(self.decoder_layers),
                              self.A[idx].clone(), self.B[idx].clone(),
                              self.best_epoch[idx.numpy()], self.validation_loss[idx.numpy()],
                              {k: v[idx.numpy()] for k, v in self.history.items()})


def fit_koopman_autoencoder(Y, U, seeds, config=None, split_seeds=None):
    """Fit ``P`` Koopman autoencoders side by side (the SN identification).

    Parameters
    ----------
    Y : array_like, shape (P, N, T, D) or (N, T, D)
        Measurements under random control, one data set per fit (a single
        data set is shared by all fits).
    U : array_like, shape (P, N, T-1, J) or (N, T-1, J)
    seeds : sequence of int
        One per fit: initialisation, minibatch order and (unless
        `split_seeds` is given) the train/validation split.
    config : AutoencoderConfig, optional
    split_seeds : sequence of int, optional
        One per fit: the seed of its train/validation split (default:
        `seeds`). Fits of the same data with the same split seed hold out
        the same sequences, so their held-out losses compare.

    Returns
    -------
    AutoencoderFit

    Notes
    -----
    The loss of one window ``y_t .. y_{t+L}`` is, with ``g = psi(y)``,
    ``w0 |dec(g_t) - y_t|^2`` (reconstruction, averaged over all samples of
    the window), ``w1 |ghat_{t+l} - g_{t+l}|^2`` (latent prediction) and
    ``w2 |dec(ghat_{t+l}) - y_{t+l}|^2`` (measurement prediction), where
    ``ghat_{t+l} = A ghat_{t+l-1} + B u_{t+l-1}``, ``ghat_t = g_t``, for
    ``l = 1..L``. Measurements are standardised per channel during the fit.
    Training is minibatch Adam by default (see `AutoencoderConfig.solver`
    for the alternatives), with early stopping on the held-out sequences.

    Examples
    --------
    >>> import systems
    >>> Y, U = systems.vanderpol().random_control_data(20, 50, seed=0)
    >>> fit = fit_koopman_autoencoder(Y, U, seeds=[0], config=AutoencoderConfig(max_epochs=50))
    >>> fit.A.shape, fit.B.shape
    (torch.Size([1, 2, 2]), torch.Size([1, 2, 1]))
    """
    config = AutoencoderConfig() if config is None else config
    if not isinstance(config, AutoencoderConfig):
        raise TypeError(f"config must be an AutoencoderConfig, got {type(config).__name__}")
    seeds = [int(s) for s in np.atleast_1d(seeds)]
    P = len(seeds)
    if P == 0:
        raise ValueError("seeds must not be empty")
    Y = as_float_array(Y, "Y")
    U = as_float_array(U, "U")
    if Y.ndim == 3:
        Y = np.repeat(Y[None], P, axis=0)
        U = np.repeat(U[None], P, axis=0)
    if Y.ndim != 4 or U.ndim != 4 or Y.shape[0] != P or U.shape[:3] != (P, Y.shape[1], Y.shape[2] - 1):
        raise ValueError(f"Y must be (P, N, T, D) and U (P, N, T-1, J) with P = len(seeds) = {P}, "
                         f"got {Y.shape} and {U.shape}")
    _, N, T, D = Y.shape
    J = U.shape[-1]
    K, L = config.K, config.horizon
    if T <= L:
        raise ValueError(f"sequences of T={T} samples are too short for horizon L={L}")
    n_val = max(1, int(round(config.validation_fraction * N)))
    if N - n_val < 1:
        raise ValueError(f"need at least 2 sequences for a train/validation split, got {N}")

    # Standardise per channel with the statistics of each fit's own data.
    mu = Y.mean(axis=(1, 2))                          # (P, D)
    sd = Y.std(axis=(1, 2)) + 1e-12
    Yn = torch.from_numpy(np.ascontiguousarray((Y - mu[:, None, None]) / sd[:, None, None]))
    Ut = torch.from_numpy(np.ascontiguousarray(U))

    split_seeds = seeds if split_seeds is None else [int(s) for s in np.atleast_1d(split_seeds)]
    if len(split_seeds) != P:
        raise ValueError(f"split_seeds must hold one seed per fit ({P}), got {len(split_seeds)}")
    perms = np.stack([np.random.default_rng([s, 7]).permutation(N) for s in split_seeds])
    tr_idx = torch.from_numpy(perms[:, n_val:])
    va_idx = torch.from_numpy(perms[:, :n_val])
    ar = torch.arange(P)[:, None]
    data = {"train": (Yn[ar, tr_idx], Ut[ar, tr_idx]), "validation": (Yn[ar, va_idx], Ut[ar, va_idx])}

    psi = mlp_init((D, config.hidden, K), seeds)
    dec = mlp_init((K, config.hidden, D), [s + 1_000_003 for s in seeds])
    gens = [generator_for(s + 2_000_003) for s in seeds]
    A = torch.stack([torch.eye(K, dtype=torch.float64) * 0.9 + 0.01 * torch.randn(K, K, generator=g, dtype=torch.float64)
                     for g in gens]).requires_grad_(True)
    Bm = torch.stack([0.1 * torch.randn(K, J, generator=g, dtype=torch.float64)
                      for g in gens]).requires_grad_(True)
    params = [t for layer in psi + dec for t in layer] + [A, Bm]

    train = {"segments": _train_adam_segments, "bfgs": _train_bfgs, "adam": _train_adam,
             "adam-autograd": _train_adam_autograd}[config.solver]
    best, best_val, best_epoch, hist_tr, hist_va = train(params, len(psi), data, seeds, config)

    with torch.no_grad():
        it = iter(best)
        psi_b = [(next(it), next(it)) for _ in psi]
        dec_b = [(next(it), next(it)) for _ in dec]
        A_b, B_b = next(it), next(it)
        # Fold the standardisation into the first encoder and last decoder layer.
        mu_t = torch.from_numpy(mu)
        sd_t = torch.from_numpy(sd)
        W0, b0 = psi_b[0]
        psi_b[0] = (W0 / sd_t[:, None, :], b0 - (W0 @ (mu_t / sd_t).unsqueeze(-1)).squeeze(-1))
        Wl, bl = dec_b[-1]
        dec_b[-1] = (Wl * sd_t[:, :, None], bl * sd_t + mu_t)
    return AutoencoderFit(psi_layers=[(W.clone(), b.clone()) for W, b in psi_b],
                          decoder_layers=[(W.clone(), b.clone()) for W, b in dec_b],
                          A=A_b.clone(), B=B_b.clone(), best_epoch=best_epoch,
                          validation_loss=best_val,
                          history={"train_loss": hist_tr, "validation_loss": hist_va})


def identification_data(plant, seeds, n_sequences=100, T=200, integrator="fast"):
    """Random-control identification data of each seed, stacked: ``(P, N, T, D)``, ``(P, N, T-1, J)``.

    Seed ``s`` gives the same draws as ``plant.random_control_data(n_sequences, T, seed=s)``
    (initial states, uniform controls within the input bound, then measurement
    noise, from one generator).

    Parameters
    ----------
    plant : systems.ControlSystem
    seeds : sequence of int
    n_sequences, T : int
    integrator : {"fast", "cvodes"}, default "fast"
        ``"fast"`` integrates on the compiled RK4 path of the training engine
        (tested against CVODES to 1e-6, far below the 1e-2 noise; decision D11
        of the README); ``"cvodes"`` uses the CVODES reference,
        :meth:`systems.ControlSystem.random_control_data`.

    Returns
    -------
    Y : numpy.ndarray, shape (P, N, T, D)
    U : numpy.ndarray, shape (P, N, T-1, J)

    Examples
    --------
    >>> import systems
    >>> Y, U = identification_data(systems.vanderpol(), [0, 1], n_sequences=3, T=20)
    >>> Y.shape, U.shape
    ((2, 3, 20, 2), (2, 3, 19, 1))
    """
    if integrator not in DATA_INTEGRATORS:
        raise ValueError(f"integrator must be one of {DATA_INTEGRATORS}, got {integrator!r}")
    if integrator == "cvodes":
        data = [plant.random_control_data(n_sequences, T, seed=s) for s in seeds]
        return np.stack([d[0] for d in data]), np.stack([d[1] for d in data])
    from .simulator import fast_simulator
    sim = fast_simulator(plant)
    lo, hi = plant.input_bounds
    Ys, Us = [], []
    for s in seeds:
        rng = np.random.default_rng(s)
        x0 = plant.sample_initial_states(n_sequences, rng)
        U = rng.uniform(lo, hi, size=(n_sequences, T - 1, plant.n_inputs))
        X = sim.open_loop(x0, U)
        Ys.append(sim.measure(X, plant.measurement_noise(rng, n_sequences, T)))
        Us.append(U)
    return np.stack(Ys), np.stack(Us)


# Initialisation seed of restart k of the SN fit of seed s: s + k * _RESTART_STRIDE.
_RESTART_STRIDE = 100_003


def identify_sn(plant, seeds, K, options, restarts=(0,)):
    """SN identification of `plant` for each seed, batched: an :class:`AutoencoderFit`.

    The data of seed ``s`` is :func:`identification_data` of that seed with
    ``options.n_sequences`` sequences of ``options.T`` samples.

    Parameters
    ----------
    plant : systems.ControlSystem
    seeds : sequence of int
    K : int
        Latent dimension (the number of target poles).
    options : koopman_place.DesignOptions
    restarts : sequence of int, optional
        Restart numbers ``k``: each seed's data is fitted once per ``k``, from
        the initialisation of seed ``s + k * 100003`` and with the split of
        seed ``s`` (decision D21 of the README). Restart 0 is the fit of seed
        ``s`` itself. Fits come seed-major: ``len(restarts)`` per seed.
    """
    restarts = [int(k) for k in restarts]
    Y, U = identification_data(plant, seeds, options.n_sequences, options.T,
                               integrator=options.data_integrator)
    R = len(restarts)
    return fit_koopman_autoencoder(np.repeat(Y, R, axis=0), np.repeat(U, R, axis=0),
                                   [s + k * _RESTART_STRIDE for s in seeds for k in restarts],
                                   options.autoencoder_config(K),
                                   split_seeds=[s for s in seeds for _ in restarts])
