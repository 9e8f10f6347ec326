"""Differentiable Hankel-DMD eigenvalue error, guarded against degenerate runs.

:func:`eigenvalue_loss` gives the same numbers as
:func:`koopman_place.dmd.hankel_dmd_eigvals` followed by the eigenvalue
error (to rounding), with a gradient w.r.t. the runs ``Y``. Its backward
never produces NaN or inf: a run whose rank-``K`` subspace is not
separated from the rest of the spectrum, whose truncation masked a
singular value (constant runs), or whose DMD eigenvalues are (nearly)
repeated contributes its value but no gradient, and is counted.

The gradient is that of the subspace form of the DMD matrix,
``Ahat = (U^T H2 H1^T U) (U^T H1 H1^T U)^-1``, which equals the
eigenvalue-solver form ``U^T H2 H1^T U S^-2`` on the data but depends on
``U`` only through its span: so only the gap between the ``K``-th and
the ``K+1``-th singular value enters the backward, not gaps inside the
top ``K``.
"""

import itertools

import numpy as np
import torch

from .dmd import _EPS, _sort_eigvals

__all__ = ["eigenvalue_loss", "hankel_dmd_eigvals_diff"]

#: Relative gap (to s_1^2) below which a run's subspace is treated as not separated.
GAP_TOL = 1e-10
#: Relative eigenvalue separation below which a run's DMD eigenvalues count as repeated.
SEP_TOL = 1e-6


class _TopEigh(torch.autograd.Function):
    """Leading `rank` eigenpairs of symmetric ``G``, with a gap-masked backward.

    The backward keeps only the coupling of the leading eigenvectors to the
    trailing ones (the derivative of the subspace); couplings with a gap
    below ``GAP_TOL * lambda_1`` are set to zero (such runs are flagged by
    the caller and get no gradient).
    """

    @staticmethod
    def forward(ctx, G, rank):
        evals, evecs = torch.linalg.eigh(G)
        ctx.save_for_backward(evals, evecs)
        ctx.rank = rank
        return evals[..., -rank:].flip(-1), evecs[..., -rank:].flip(-1)

    @staticmethod
    def backward(ctx, g_s2, g_U):
        evals, evecs = ctx.saved_tensors
        r = ctx.rank
        lam_top = evals[..., -r:].flip(-1)
        V_top = evecs[..., -r:].flip(-1)
        gG = torch.zeros_like(evecs[..., :, :1] @ evecs[..., :1, :])
        if g_s2 is not None:
            gG = gG + (V_top * g_s2.unsqueeze(-2)) @ V_top.mT
        if g_U is not None and evals.shape[-1] > r:
            lam_rest = evals[..., :-r]
            V_rest = evecs[..., :-r]
            diff = lam_top.unsqueeze(-2) - lam_rest.unsqueeze(-1)     # (.., m-r, r)
            scale = evals[..., -1:].abs().unsqueeze(-1)
            ok = diff.abs() > GAP_TOL * scale
            coef = torch.where(ok, 1.0 / torch.where(ok, diff, torch.ones_like(diff)),
                               torch.zeros_like(diff))
            C = (V_rest.mT @ g_U) * coef                                  # (.., m-r, r)
            gG = gG + V_rest @ C @ V_top.mT
        gG = 0.5 * (gG + gG.mT)
        return gG, None


def _hankel_gram(Y, delay):
    T, D = Y.shape[-2:]
    n_cols = T - delay
    batch = Y.shape[:-2]
    # Eigenvalues do not depend on the scale of a run, so the scale carries no gradient.
    scale = Y.detach().abs().amax(dim=(-2, -1), keepdim=True)
    Ys = Y / torch.where(scale > 0, scale, torch.ones((), dtype=torch.float64))
    Ht = Ys.unfold(-2, delay + 1, 1).transpose(-1, -2).reshape(batch + (n_cols, D * (delay + 1)))
    return Ht.mT @ Ht, D * delay, n_cols


def hankel_dmd_eigvals_diff(Y, delay=5, rank=2):
    """Differentiable :func:`~koopman_place.dmd.hankel_dmd_eigvals` and a per-run gradient flag.

    Parameters
    ----------
    Y : torch.Tensor, shape (..., T, D)
        Real float64 runs (checked by the caller).
    delay, rank : int

    Returns
    -------
    eigvals : torch.Tensor of complex128, shape (..., rank)
        Same values and order as :func:`~koopman_place.dmd.hankel_dmd_eigvals`.
    ok : torch.Tensor of bool, shape (...)
        False for runs that carry no gradient (degenerate, see module notes).

    Examples
    --------
    >>> from koopman_place.dmd import hankel_dmd_eigvals
    >>> z = (0.95 * np.exp(0.2j)) ** np.arange(200)
    >>> Y = torch.tensor(np.stack([z.real, z.imag], -1)[None], requires_grad=True)
    >>> lam, ok = hankel_dmd_eigvals_diff(Y)
    >>> bool(torch.allclose(lam.detach(), hankel_dmd_eigvals(Y.detach()), atol=1e-12)), bool(ok[0])
    (True, True)
    """
    G, rows, n_cols = _hankel_gram(Y, delay)
    D = Y.shape[-1]
    s2, U = _TopEigh.apply(G[..., :rows, :rows], rank)
    s2d = s2.detach()
    masked = s2d <= max(rows, n_cols) * _EPS * s2d[..., :1]
    s2_inv = s2d.reciprocal().masked_fill(masked, 0.0)
    M = U.mT @ G[..., D:, :rows] @ U
    A_value = (M * s2_inv[..., None, :]).detach()
    ok = ~masked.any(-1)
    if rows > rank:
        evals = torch.linalg.eigvalsh(G[..., :rows, :rows].detach())
        gap = evals[..., -rank] - evals[..., -rank - 1]
        ok = ok & (gap > GAP_TOL * evals[..., -1].abs())
    eye = torch.eye(rank, dtype=torch.float64)
    okm = ok[..., None, None]
    Lam = U.mT @ G[..., :rows, :rows] @ U
    A_sub = M @ torch.linalg.inv(torch.where(okm, Lam, eye))
    A_grad = torch.where(okm, A_sub, torch.zeros((), dtype=torch.float64))
    A = A_value + (A_grad - A_grad.detach())
    lam_value = _sort_eigvals(torch.linalg.eigvals(A_value))
    if rank > 1:
        d = (lam_value[..., :, None] - lam_value[..., None, :]).abs()
        d = d + torch.diag(torch.full((rank,), np.inf, dtype=torch.float64))
        ok = ok & (d.amin(dim=(-2, -1)) > SEP_TOL * (1.0 + lam_value.abs().amax(-1)))
    okm2 = ok[..., None, None]
    # Well-separated stand-in for degenerate runs, so eigvals' backward stays finite.
    safe = torch.diag(torch.arange(1, rank + 1, dtype=torch.float64))
    lam_g = torch.linalg.eigvals(torch.where(okm2, A, safe))
    # Same input as lam_value where ok, so the same order after sorting.
    lam_g = _sort_eigvals(lam_g)
    lam = lam_value + torch.where(ok[..., None], lam_g - lam_g.detach(),
                                  torch.zeros((), dtype=torch.complex128))
    return lam, ok


def _run_errors(targets, lam, matching):
    dist = _abs(targets[..., :, None] - lam[..., None, :])         # (..., K, K')
    if matching == "nearest":
        return dist.min(dim=-1).values.mean(dim=-1)
    K = targets.shape[-1]
    if K != lam.shape[-1]:
        raise ValueError("matching='one-to-one' needs as many estimates as targets")
    if K <= 6:
        perms = torch.tensor(list(itertools.permutations(range(K))), dtype=torch.int64)
        picked = dist[..., torch.arange(K), perms]                     # (..., K!, K)
        return picked.mean(-1).min(-1).values
    from scipy.optimize import linear_sum_assignment
    flat = dist.detach().reshape(-1, K, K).numpy()
    cols = np.stack([linear_sum_assignment(c)[1] for c in flat]).reshape(dist.shape[:-1])
    return torch.gather(dist, -1, torch.from_numpy(cols).unsqueeze(-1)).squeeze(-1).mean(-1)


def _abs(z):
    # |z| whose gradient at z = 0 is 0 instead of 0/0.
    r2 = z.real ** 2 + z.imag ** 2
    pos = r2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, r2, torch.ones_like(r2))),
                       torch.zeros_like(r2))


def eigenvalue_loss(Y, targets, delay=5, matching="nearest"):
    """Eigenvalue error of Hankel DMD per run, differentiable in ``Y``.

    Parameters
    ----------
    Y : torch.Tensor, shape (..., T, D)
        Runs (float64), e.g. from :func:`koopman_place.pathwise.closed_loop_torch`.
    targets : array_like or torch.Tensor, shape (K,) or (..., K)
        Target eigenvalues; the DMD rank is ``K``. Leading dimensions broadcast with `Y`'s.
    delay : int, default 5
    matching : {"nearest", "one-to-one"}
        ``"nearest"``: each target to its nearest estimate (the paper's error,
        :func:`koopman_place.dmd.eigenvalue_error`). ``"one-to-one"``: the
        assignment of targets to estimates with the least mean distance
        (all permutations for ``K <= 6``; the assignment is piecewise
        constant and carries no gradient).

    Returns
    -------
    err : torch.Tensor of float64, shape (...)
        Error of each run.
    ok : torch.Tensor of bool, shape (...)
        False for degenerate runs, which carry no gradient.

    Raises
    ------
    TypeError
        If `Y` is not a real torch tensor.
    ValueError
        If `matching` is unknown, `Y` is not finite, or the shapes do not fit.

    Examples
    --------
    >>> z = (0.95 * np.exp(0.2j)) ** np.arange(200)
    >>> Y = torch.tensor(np.stack([z.real, z.imag], -1)[None], requires_grad=True)
    >>> err, ok = eigenvalue_loss(Y, [0.9 * np.exp(0.2j), 0.9 * np.exp(-0.2j)])
    >>> round(float(err[0]), 6)
    0.05
    >>> err.sum().backward(); bool(torch.isfinite(Y.grad).all())
    True
    """
    if matching not in ("nearest", "one-to-one"):
        raise ValueError(f"matching must be 'nearest' or 'one-to-one', got {matching!r}")
    if not isinstance(Y, torch.Tensor) or Y.is_complex():
        raise TypeError("Y must be a real torch.Tensor")
    Y = Y.to(torch.float64)
    if Y.ndim < 2 or Y.shape[-2] <= delay:
        raise ValueError(f"Y must have shape (..., T, D) with T > delay, got {tuple(Y.shape)}")
    if not bool(torch.isfinite(Y.detach()).all()):
        raise ValueError("Y must be finite")
    t = torch.as_tensor(np.asarray(targets) if not torch.is_tensor(targets) else targets)
    t = t.detach().to(torch.complex128)
    K = t.shape[-1]
    if K > min(Y.shape[-1] * delay, Y.shape[-2] - delay):
        raise ValueError(f"{K} targets exceed the rank of the Hankel matrix")
    lam, ok = hankel_dmd_eigvals_diff(Y, delay, K)
    return _run_errors(t, lam, matching), ok
