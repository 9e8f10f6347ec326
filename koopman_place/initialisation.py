"""Starting points of the end-to-end learner, from data only, and their selection by validation.

The paper starts the Koopman policy ``u = -F(A, B) psi(y)`` from the SN
(Koopman autoencoder) fit. Its hypothesis class also contains every affine
state feedback ``u = u_e - k (y - y_e)``: ``psi`` can be an affine map
through its ReLU layer (``relu(z) - relu(-z) = z``) and ``F(A, B)`` any gain
of full row rank. This module builds such starting points from the same
identification data (nothing here reads the plant's equations):

- ``"sl"``: the global least-squares model ``y[t+1] = A y[t] + B u[t]``
  (the SL design as a Koopman policy);
- ``"local"``: a linear model fitted by least squares weighted towards an
  operating point estimated from the data (:func:`estimate_operating_point`,
  :func:`fit_local_linear_model`), one candidate per kernel bandwidth;
- ``"sn"``: the SN fit, the paper's start.

:func:`select_initialisation` runs every candidate on the fixed validation
runs of the policy-gradient engine and keeps the best one per job (decision
D12 of the README).
"""

import dataclasses

import numpy as np
import torch

from ._validation import complete_pole_set
from .acker import ControllabilityError, acker_np
from .engine import _draw, _errors, run_rngs
from .nn import mlp_init
from .place import place_np
from .policies import KoopmanPolicy
from .simulator import fast_simulator

__all__ = ["OperatingPointEstimate", "estimate_operating_point", "fit_local_linear_model",
           "affine_koopman_parameters", "linear_candidates", "select_initialisation",
           "INIT_CHOICES", "RANK_TOL", "measurement_subspace", "BOUND_SHARE",
           "off_bound_transitions"]

#: Values of ``DesignOptions.init``.
INIT_CHOICES = ("select", "sn", "local", "sl")


@dataclasses.dataclass
class OperatingPointEstimate:
    """An operating point estimated from data.

    Attributes
    ----------
    y : numpy.ndarray, shape (D,)
    u : numpy.ndarray, shape (J,)
    rule : str
        ``"origin"`` (the data say that a steady input holds the origin) or
        ``"natural"`` (the equilibrium of the local model under ``u = 0``).
    """

    y: np.ndarray
    u: np.ndarray
    rule: str


def _affine_fit(Y, U, weights=None):
    """Weighted least squares ``y[t+1] = A y[t] + B u[t] + c``; returns A, B, c and residual std."""
    D, J = Y.shape[-1], U.shape[-1]
    y0 = Y[..., :-1, :].reshape(-1, D)
    y1 = Y[..., 1:, :].reshape(-1, D)
    u = U.reshape(-1, J)
    Z = np.concatenate([y0, u, np.ones((len(y0), 1))], axis=1)
    if weights is None:
        weights = np.ones(len(y0))
    sw = np.sqrt(weights)[:, None]
    theta, *_ = np.linalg.lstsq(Z * sw, y1 * sw, rcond=None)
    resid = y1 - Z @ theta
    wsum = weights.sum()
    std = np.sqrt((weights[:, None] * resid ** 2).sum(0) / wsum)
    return theta[:D].T, theta[D:D + J].T, theta[-1], std


def _kernel_weights(Y, center, bandwidth, keep=None):
    """Gaussian weights of the samples ``y[t]`` around `center`, in per-channel standardised units.

    `keep` (``(N, T-1)`` bool, optional) leaves out transitions: they get
    weight 0 and do not count in the standardisation.
    """
    D = Y.shape[-1]
    y0 = Y[..., :-1, :].reshape(-1, D)
    keep = None if keep is None else keep.reshape(-1)
    scale = (y0 if keep is None else y0[keep]).std(axis=0) + 1e-12
    d2 = (((y0 - center) / scale) ** 2).sum(1)
    w = np.exp(-0.5 * d2 / bandwidth ** 2)
    return w if keep is None else w * keep


# Identification data of a plant that spends more than this share of its transitions at its
# state bounds (an unstable plant under random controls) has its bound-clipped transitions left
# out of the local fits (decision D12 of the README). The paper's plants: 1.9% at most.
BOUND_SHARE = 0.05


def off_bound_transitions(Y, state_bounds, noise_std, share=BOUND_SHARE):
    """The transitions of identity-measured data away from the state bounds, or None.

    A sample lies at a bound when some channel is within five noise standard
    deviations of it (the state is clipped to the bound after every step, and
    the measurement adds the noise). A transition is kept when neither of its
    samples lies at a bound.

    Parameters
    ----------
    Y : numpy.ndarray, shape (N, T, D)
        Measurements of the state itself (``y = x + noise``).
    state_bounds : pair of numpy.ndarray, shape (D,)
    noise_std : float
    share : float
        The mask is returned only when more than this share of the
        transitions is left out; below it, None (use every transition).

    Returns
    -------
    numpy.ndarray of bool, shape (N, T-1), or None
    """
    lo, hi = (np.asarray(b, dtype=float) for b in state_bounds)
    tol = 5.0 * float(noise_std)
    at = ((np.abs(Y - lo) <= tol) | (np.abs(Y - hi) <= tol)).any(axis=-1)
    keep = ~(at[:, :-1] | at[:, 1:])
    if 1.0 - keep.mean() <= share or not keep.any():
        return None
    return keep


def estimate_operating_point(Y, U, bandwidth=0.5, n_iter=3, keep=None):
    """Estimate from data the operating point of the textbook design (decision D9 of the README).

    The rule is that of the model-based linearisation design, applied to
    fitted local affine models ``y[t+1] = A y + B u + c`` instead of the
    equations: the origin with the steady input ``u_e`` that holds it, where
    the data say one exists (the offset ``B u_e + c`` that no input cancels
    is below the one-step residual std in every channel); otherwise the
    equilibrium of the local model under ``u = 0``, refitted around itself
    `n_iter` times.

    Parameters
    ----------
    Y : numpy.ndarray, shape (N, T, D)
    U : numpy.ndarray, shape (N, T-1, J)
    bandwidth : float
        Kernel width, in standard deviations of the data.
    n_iter : int
        Refits around the current estimate.
    keep : numpy.ndarray of bool, shape (N, T-1), optional
        Transitions to fit (:func:`off_bound_transitions`); all by default.

    Returns
    -------
    OperatingPointEstimate

    Examples
    --------
    >>> import systems
    >>> Y, U = systems.vanderpol().random_control_data(20, 100, seed=0)
    >>> estimate_operating_point(Y, U).rule
    'origin'
    """
    D, J = Y.shape[-1], U.shape[-1]
    u_lo, u_hi = U.reshape(-1, J).min(0), U.reshape(-1, J).max(0)
    A, B, c, std = _affine_fit(Y, U, _kernel_weights(Y, np.zeros(D), bandwidth, keep))
    u_e, *_ = np.linalg.lstsq(B, -c, rcond=None)
    offset = B @ u_e + c
    if np.all(np.abs(offset) <= std) and np.all((u_e >= u_lo) & (u_e <= u_hi)):
        return OperatingPointEstimate(np.zeros(D), u_e, "origin")
    y_e = np.zeros(D)
    for _ in range(n_iter + 1):
        try:
            y_e = np.linalg.solve(np.eye(D) - A, c)
        except np.linalg.LinAlgError:
            break
        A, B, c, std = _affine_fit(Y, U, _kernel_weights(Y, y_e, bandwidth, keep))
    return OperatingPointEstimate(y_e, np.zeros(J), "natural")


def fit_local_linear_model(Y, U, point, bandwidth=0.5, keep=None):
    """Linear model in deviations from an operating point, by kernel-weighted least squares.

    ``y[t+1] - y_e = A (y[t] - y_e) + B (u[t] - u_e) + r``, with the samples
    weighted by a Gaussian kernel around ``y_e`` (`bandwidth` in standard
    deviations of the data); the affine rest ``r`` absorbs the offset of an
    inexact operating point. `keep` (``(N, T-1)`` bool, optional) selects
    the transitions to fit.

    Returns
    -------
    A : numpy.ndarray, shape (D, D)
    B : numpy.ndarray, shape (D, J)
    """
    A, B, _, _ = _affine_fit(Y, U, _kernel_weights(Y, point.y, bandwidth, keep))
    return A, B


def _place(A, B, poles, max_cond):
    # The gains KoopmanPolicy computes: Ackermann for one input, and for
    # several the Sylvester placement at the G that robust_gain_parameters
    # chooses, which is also the policy's default starting G.
    if B.shape[1] == 1:
        return acker_np(A, B, poles, max_cond=max_cond)
    return place_np(A, B, poles, max_cond=max_cond)


def affine_koopman_parameters(k, y_e, u_e, A_lat, B_lat, poles, hidden, seed, max_cond=1e8):
    """Koopman-policy parameters whose control law is ``u = u_e - k (y - y_e)``.

    With ``F = F(A_lat, B_lat)`` (J x K, full row rank) the gain the policy
    computes, ``M = pinv(F) k`` and ``psi(y) = M (y - y_e) - pinv(F) u_e``
    give ``-F psi(y) = u_e - k (y - y_e)``. ``psi`` is the ReLU network
    ``W2 relu(W1 y + b1) + b2`` with ``W1 = [M; -M]`` in its first ``2K``
    hidden units; the other units get the seed's random weights and zero
    output weights, so they do not change the law but can learn.

    Parameters
    ----------
    k : numpy.ndarray, shape (J, D)
    y_e : numpy.ndarray, shape (D,)
    u_e : numpy.ndarray, shape (J,)
    A_lat, B_lat : numpy.ndarray, shapes (K, K), (K, J)
        Latent model; Ackermann (or place) on it gives F.
    poles : numpy.ndarray of complex, shape (K,)
    hidden : int
        Hidden width of psi; at least 2K.
    seed : int
    max_cond : float

    Returns
    -------
    psi_layers : list of (W, b) torch tensors, ``(1, hidden, D)``, ``(1, hidden)``, ``(1, K, hidden)``, ``(1, K)``
    A, B : torch.Tensor, ``(1, K, K)``, ``(1, K, J)``

    Raises
    ------
    ValueError
        If ``hidden < 2K``.
    ControllabilityError
        If the latent pair cannot place the poles.
    """
    J, D = k.shape
    K = len(poles)
    if hidden < 2 * K:
        raise ValueError(f"hidden must be at least 2K = {2 * K} to hold an affine law, got {hidden}")
    F = _place(A_lat, B_lat, poles, max_cond)
    Fp = np.linalg.pinv(F)
    M = Fp @ k
    b_out = -Fp @ u_e
    (W1, b1), (W2, b2) = [(W[0].detach().numpy().copy(), b[0].detach().numpy().copy())
                          for W, b in mlp_init((D, hidden, K), [seed])]
    W1[:K], W1[K:2 * K] = M, -M
    b1[:K], b1[K:2 * K] = -M @ y_e, M @ y_e
    W2[:] = 0.0
    W2[:, :K], W2[:, K:2 * K] = np.eye(K), -np.eye(K)
    b2[:] = b_out
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]  # noqa: E731
    return [(t(W1), t(b1)), (t(W2), t(b2))], t(A_lat), t(B_lat)


def _latent_pair(A, B, K):
    """A K-dimensional latent pair from a D-dimensional model, ``K <= D`` (the leading block)."""
    return A[:K, :K], B[:K]


# Principal directions of the standardised measurements whose singular value is below this
# fraction of the largest carry nothing but noise (redundant sensors; decision D12 of the README).
# The paper's plants sit at 0.41 or more; a duplicated or summed sensor at noise 1e-2 near 0.01.
RANK_TOL = 0.05


def measurement_subspace(Y, tol=RANK_TOL):
    """Projection onto the excited directions of the measurements, or None when all are excited.

    The samples of `Y` are centred and standardised per channel; the
    right singular vectors whose singular value is at least `tol` times the
    largest span the directions the data excite. A channel that never moves
    counts as unexcited.

    Parameters
    ----------
    Y : numpy.ndarray, shape (N, T, D)
    tol : float

    Returns
    -------
    P : numpy.ndarray, shape (r, D), or None
        ``z = P y`` are the ``r < D`` excited coordinates (rows orthonormal
        in standardised units); None when ``r = D``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> x = rng.standard_normal((4, 50, 2))
    >>> Y = np.concatenate([x, x[..., :1] + x[..., 1:]], axis=-1)   # a third, summed sensor
    >>> measurement_subspace(Y).shape
    (2, 3)
    >>> measurement_subspace(x) is None
    True
    """
    D = Y.shape[-1]
    Z = Y.reshape(-1, D)
    std = Z.std(axis=0)
    scale = np.where(std > 0, std, 1.0)
    s, Vt = np.linalg.svd((Z - Z.mean(axis=0)) / scale, full_matrices=False)[1:]
    r = int((s > tol * s[0]).sum()) if s[0] > 0 else 0
    if r == D:
        return None
    return Vt[:r] / scale


def linear_candidates(Y, U, poles, seed, options, keep=None):
    """The data-driven linear starting points of one job, as ``name -> (psi_layers, A, B)``.

    ``"sl"`` from the global least-squares model, ``"local(h)"`` from the
    kernel-weighted local model around the estimated operating point, one per
    bandwidth in ``options.init_bandwidths``. Each of these gains ``k`` also
    enters scaled, ``g k`` for every ``g != 1`` in
    ``options.init_gain_scales``, named ``"sl x1.25"`` etc. (decision D15 of
    the README): near ``|lambda| = 1`` small errors of an identified model
    move the placed poles a lot, and a gain-margin scan on the validation
    runs of the real plant corrects the loop gain from data. A model that
    cannot place the poles is left out. With more target poles than
    measurements (``K > D``, a lifted latent space) no law ``u = u_e - k (y -
    y_e)`` can place them all, so there are none: the start is then the SN
    fit alone, as in the paper.

    Measurements that excite fewer than ``D`` directions (redundant sensors,
    :func:`measurement_subspace`) would give a model with a mode that is
    noise alone, and placing a pole on it takes a huge gain. There the
    models are fitted in the ``r >= K`` excited coordinates ``z = P y``
    instead, and their laws ``u = u_e - k_z (P y - z_e)`` are named
    ``"sl[pc2]"``, ``"local(0.5)[pc2]"`` and so on (unless `extra_poles` is
    given, which fixes the model's dimension at ``D``).

    `keep` (``(N, T-1)`` bool, :func:`off_bound_transitions`) restricts the
    local models to those transitions: an unstable plant under random
    controls spends most of its data clipped at its state bounds, and those
    transitions, of zero motion, outweigh the few near the operating point
    in the kernel-weighted fits (the global least-squares model, the SL
    baseline's, keeps every transition).

    Parameters
    ----------
    Y : numpy.ndarray, shape (N, T, D)
    U : numpy.ndarray, shape (N, T-1, J)
    poles : numpy.ndarray of complex, shape (K,)
    seed : int
    options : koopman_place.DesignOptions
    """
    D, J = Y.shape[-1], U.shape[-1]
    K = len(poles)
    if K > D:
        return {}
    P = measurement_subspace(Y) if options.extra_poles is None else None
    if P is not None and P.shape[0] < K:
        P = None
    tag = "" if P is None else f"[pc{P.shape[0]}]"
    Z = Y if P is None else Y @ P.T
    n = Z.shape[-1]
    design = complete_pole_set(poles, n, options.extra_poles, label="the linear start")
    models = {}
    from .identification import fit_linear_model
    A, B = fit_linear_model(Z, U)
    models["sl" + tag] = (A, B, np.zeros(n), np.zeros(J))
    for h in options.init_bandwidths:
        point = estimate_operating_point(Z, U, bandwidth=h, keep=keep)
        A, B = fit_local_linear_model(Z, U, point, bandwidth=h, keep=keep)
        models[f"local({h:g}){tag}"] = (A, B, point.y, point.u)
    out = {}
    for name, (A, B, y_e, u_e) in models.items():
        try:
            k = _place(A, B, design, options.max_cond)
            if P is not None:
                # u = u_e - k_z (P y - z_e) as a law in y: k = k_z P, about any y_e with P y_e = z_e.
                k, y_e = k @ P, np.linalg.pinv(P) @ y_e
            A_lat, B_lat = _latent_pair(A, B, K)
            for g in options.init_gain_scales:
                out[name if g == 1.0 else f"{name} x{g:g}"] = affine_koopman_parameters(
                    g * k, y_e, u_e, A_lat, B_lat, poles, options.hidden, seed, options.max_cond)
        except (ControllabilityError, ValueError, np.linalg.LinAlgError):
            continue
    return out


def validation_errors(plant, policy, targets, seeds, config, stream="validation", n_runs=None):
    """Mean error of each member of `policy` on the engine's validation runs of its seed, ``(P,)``.

    These are exactly the runs the engine validates on (same seeds, same
    draws), so the error of the selected start is the engine's epoch-0 error.
    ``stream="selection"`` draws `n_runs` further runs of each seed instead,
    independent of the validation runs (decision D17).
    """
    n_val, T = (config.n_validation if n_runs is None else n_runs), config.T
    x0, ey, _ = _draw(plant, run_rngs(seeds, stream), n_val, T)
    P = policy.n_policies
    sim = fast_simulator(plant, policy.layer_sizes)
    pidx = np.repeat(np.arange(P), n_val)
    Y, _, _ = sim.closed_loop(x0, policy.theta(), T, pidx, ey)
    tp = np.asarray(targets)[pidx]
    return _errors(Y, tp, config.delay, config.matching, config.dmd).reshape(P, n_val).mean(1)


def _stack(cands):
    psi = [(torch.cat([c[0][i][0] for c in cands]), torch.cat([c[0][i][1] for c in cands]))
           for i in range(len(cands[0][0]))]
    return psi, torch.cat([c[1] for c in cands]), torch.cat([c[2] for c in cands])


#: Candidates per job scored again on the selection runs (decision D17).
SELECTION_LEADERS = 8


def select_initialisation(plant, jobs, candidates, options):
    """Pick, for every job, the candidate start with the lowest validation error.

    With ``options.init_selection_runs`` above ``n_validation``, the
    :data:`SELECTION_LEADERS` best candidates on the validation runs are run
    again on further runs of their seed (the ``"selection"`` stream), and
    ranked by their mean error over all ``init_selection_runs`` runs; the
    others follow in validation order (decision D17 of the README).

    Parameters
    ----------
    plant : systems.ControlSystem
    jobs : list of (poles, seed)
    candidates : list of dict
        Per job, ``name -> (psi_layers, A, B)`` (single-member tensors).
    options : koopman_place.DesignOptions

    Returns
    -------
    policy : KoopmanPolicy
        One member per job, started at its best candidate.
    report : list of dict
        Per job: ``chosen``, ``validation`` (name -> error on the validation
        runs), ``selection`` (name -> mean error over all selection runs, for
        the re-scored leaders; empty when off) and ``ranking`` (names from
        best to worst).
    """
    config = options.train_config()
    flat, owner = [], []
    for j, cands in enumerate(candidates):
        for name, c in cands.items():
            flat.append(c)
            owner.append((j, name))
    psi, A, B = _stack(flat)
    targets = np.stack([jobs[j][0] for j, _ in owner])
    seeds = [jobs[j][1] for j, _ in owner]
    policy = KoopmanPolicy(psi, A, B, targets, max_cond=options.max_cond)
    err = validation_errors(plant, policy, targets, seeds, config)
    report = [{"validation": {}, "selection": {}} for _ in jobs]
    for (j, name), e in zip(owner, err):
        report[j]["validation"][name] = float(e)
    rankings = [sorted(r["validation"], key=lambda n: (r["validation"][n], n)) for r in report]
    n_more = options.init_selection_runs - config.n_validation
    if n_more > 0:
        # With many candidates the best of 20 runs is partly luck; the leaders
        # are scored again on further runs, and ranked on all runs together.
        top = [(j, n) for j, rk in enumerate(rankings) for n in rk[:SELECTION_LEADERS]]
        idx = {o: i for i, o in enumerate(owner)}
        sub = policy.select([idx[o] for o in top])
        more = validation_errors(plant, sub, targets[[idx[o] for o in top]],
                                 [jobs[j][1] for j, _ in top], config, stream="selection",
                                 n_runs=n_more)
        w = config.n_validation / options.init_selection_runs
        for (j, n), e in zip(top, more):
            report[j]["selection"][n] = float(w * report[j]["validation"][n] + (1 - w) * e)
        for j, r in enumerate(report):
            lead = sorted(r["selection"], key=lambda n: (r["selection"][n], n))
            rankings[j] = lead + [n for n in rankings[j] if n not in r["selection"]]
    chosen = []
    for j, r in enumerate(report):
        ranking = rankings[j]
        r["ranking"] = ranking
        r["chosen"] = ranking[0]
        chosen.append(candidates[j][ranking[0]])
    psi, A, B = _stack(chosen)
    return KoopmanPolicy(psi, A, B, np.stack([p for p, _ in jobs]), max_cond=options.max_cond), report
