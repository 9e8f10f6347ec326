"""Hankel dynamic mode decomposition of closed-loop runs, and the eigenvalue error reward."""

import itertools

import numpy as np
import torch

from . import _dmd_kernel
from ._validation import as_positive_int

__all__ = ["hankel_dmd_eigvals", "eigenvalue_error", "MATCHINGS"]

_EPS = np.finfo(np.float64).eps
_TINY = float(np.nextafter(0.0, 1.0))
_TAILS = {}


def _reversed_tail(n, k):
    """Index tensor ``n-1, n-2, ..., n-k`` (cached)."""
    key = (n, k)
    if key not in _TAILS:
        _TAILS[key] = torch.arange(n - 1, n - k - 1, -1)
    return _TAILS[key]


def hankel_dmd_eigvals(Y, delay=5, rank=2, *, kernel="compiled"):
    """Eigenvalues of rank-truncated Hankel DMD, for a batch of runs at once.

    Parameters
    ----------
    Y : ndarray or torch.Tensor, shape (..., T, D)
        Measured runs: time along axis -2, features along axis -1. Real and
        finite. Leading dimensions are batch dimensions.
    delay : int, optional
        Number of delays ``tau`` stacked in a Hankel column. Default 5.
    rank : int, optional
        SVD truncation rank, the number of eigenvalues returned. Default 2.
    kernel : {"compiled", "torch"}, optional
        ``"compiled"`` (default) computes each run's ``Ahat`` in generated C
        (the training reward's kernel, decision D25 of the README), which is
        about twice as fast on small batches and falls back to the torch path
        without a C compiler or for ``D * delay > 32``; ``"torch"`` is the
        torch path, the reference of every reported error. The two agree to
        rounding, not to the last bit: 1e-12 on the tests for eigenvalues of
        well-resolved singular values, 1e-10 for those of noise-level ones,
        and about 1e-8 at a repeated, defective eigenvalue, which rounding
        moves by about its square root.

    Returns
    -------
    eigvals : ndarray or torch.Tensor of complex128, shape (..., rank)
        A numpy array for numpy (or list) input, a tensor on ``Y``'s device
        for tensor input. Sorted by descending modulus (moduli within 1e-12
        of the largest count as equal), then by descending
        imaginary part (a conjugate pair lists its ``Im > 0`` member first),
        then by descending real part. The result carries no gradient.

    Raises
    ------
    TypeError
        If `delay` or `rank` is not an int, or `Y` is not real numeric data.
    ValueError
        If `kernel` is not one of the two, if `Y` has fewer than 2 dimensions
        or non-finite entries, if
        ``T <= delay``, if `delay` or `rank` is not positive, or if
        ``rank > min(D * delay, T - delay)``.

    Notes
    -----
    With ``H1``, ``H2`` of shape ``(D tau, T - tau)`` -- column ``i`` of
    ``H1`` stacks ``y_i, ..., y_{i+tau-1}``, column ``i`` of ``H2`` stacks
    ``y_{i+1}, ..., y_{i+tau}`` -- and the rank-``r`` SVD ``H1 ~ U S V^T``,
    the eigenvalues are those of ``Ahat = U^T H2 V S^{-1}``. They agree with
    PyDMD's ``HankelDMD(svd_rank=rank, d=delay).fit(Y.T).eigs``.

    Computation: ``H1`` and ``H2`` are the first and the last ``D tau``
    rows of one Hankel matrix ``H`` of shape ``(D (tau + 1), T - tau)``,
    whose transpose is a strided view of ``Y``. One batched product gives
    the Gram matrix ``H H^T``, whose blocks are ``H1 H1^T`` and
    ``H2 H1^T``. The rank-``r`` left singular vectors ``U`` and ``S^2`` of
    ``H1`` are the leading eigenpairs of ``H1 H1^T`` (one batched ``eigh``),
    and ``Ahat = U^T (H2 H1^T) U S^-2`` since ``V = H1^T U S^-1``. Only
    ``(D tau) x (D tau)`` matrices are decomposed. The training reward runs
    the same algorithm as generated C for all runs of an epoch (decision
    D25 of the README), equal to this function to rounding. Forming ``H1 H1^T``
    squares the condition number, so the singular vectors carry an error of
    about ``eps (s_1 / s_r)^2`` instead of ``eps (s_1 / s_r)``: on every test
    case, noisy constant runs included, the eigenvalues still agree with
    PyDMD's SVD to 1e-12 or better.

    Degenerate data: singular values with ``s_k^2 <= max(D tau, T - tau)
    eps s_1^2`` (below what the Gram matrix resolves) are treated as zero,
    and so are all of them when ``s_1 = 0``; the columns of ``Ahat``
    belonging to them are set to zero, which gives an eigenvalue 0 for each
    such direction instead of dividing by a rounding error. So all-zero data gives all eigenvalues 0, and a constant nonzero
    run (rank 1) gives ``[1, 0]`` for ``rank=2``. PyDMD divides by those
    rounding-level singular values and returns arbitrary values there.

    Examples
    --------
    >>> lam = 0.95 * np.exp(0.2j)
    >>> z = lam ** np.arange(200)
    >>> Y = np.stack([z.real, z.imag], axis=-1)        # (T, D) = (200, 2)
    >>> np.round(hankel_dmd_eigvals(Y, delay=5, rank=2), 10)
    array([0.93106325+0.18873586j, 0.93106325-0.18873586j])
    >>> hankel_dmd_eigvals(np.zeros((3, 50, 2))).shape
    (3, 2)
    """
    delay = as_positive_int(delay, "delay")
    rank = as_positive_int(rank, "rank")
    if not isinstance(kernel, str) or kernel not in DMD_KERNELS:
        raise ValueError(f"kernel must be one of {DMD_KERNELS}, got {kernel!r}")
    is_torch = isinstance(Y, torch.Tensor)
    device = Y.device if is_torch else None
    Yt = _as_real_float64(Y, "Y")
    if Yt.ndim < 2:
        raise ValueError(f"Y must have shape (..., T, D), got shape {tuple(Yt.shape)}")
    T, D = Yt.shape[-2:]
    if T <= delay:
        raise ValueError(f"Y has T = {T} time steps, but Hankel DMD with delay = {delay} "
                         f"needs T > delay")
    n_cols = T - delay
    if rank > min(D * delay, n_cols):
        raise ValueError(f"rank = {rank} exceeds min(D * delay, T - delay) = "
                         f"min({D * delay}, {n_cols}), the rank of the Hankel matrix")
    # Yt is a float64 CPU tensor, so .numpy() is a view; numpy's check is faster.
    if not np.isfinite(Yt.numpy()).all():
        raise ValueError(f"Y must be finite, found {int((~torch.isfinite(Yt)).sum())} "
                         f"non-finite entries")
    if Yt.numel() == 0:
        out = torch.zeros(Yt.shape[:-2] + (rank,), dtype=torch.complex128)
        return _like_input(out, is_torch, device)
    return _like_input(_sort_eigvals(_hankel_dmd_eigvals_kernel(Yt, delay, rank, kernel)),
                       is_torch, device)


def _hankel_dmd_eigvals_unsorted(Yt, delay, rank):
    """Core of :func:`hankel_dmd_eigvals` without checks and without sorting.

    `Yt` is a finite, non-empty float64 CPU tensor ``(..., T, D)`` and `delay`,
    `rank` are valid ints: the trainer calls this every epoch with inputs it
    built itself, where re-validating costs as much as the decomposition.
    The eigenvalues come in LAPACK's order, which is enough for
    :func:`_eigenvalue_error_unchecked` (a minimum does not depend on order).
    """
    T, D = Yt.shape[-2:]
    batch = Yt.shape[:-2]
    n_cols = T - delay
    rows = D * delay
    # Row i of Ht is (y_i, ..., y_{i+tau}) flattened time-major: Ht = H^T. For a
    # contiguous Y this is a view with overlapping strides; materialising it
    # costs less than the batched GEMM's slow path for such a view, with
    # bit-identical products.
    # DMD eigenvalues are invariant to scaling a run; scaling each run to a
    # unit maximum keeps its Gram matrix clear of underflow and overflow.
    # A zero run is divided by the least positive float instead of by 1: 0 / x
    # is 0 either way, and a positive scale is never below it.
    scale = Yt.abs().amax(dim=(-2, -1), keepdim=True).clamp_min_(_TINY)
    Yt = Yt / scale
    Ht = Yt.unfold(-2, delay + 1, 1).transpose(-1, -2).reshape(
        batch + (n_cols, D * (delay + 1))).contiguous()
    # One Gram matrix of the full Hankel matrix holds both H1 H1^T (top-left
    # block) and H2 H1^T (rows shifted by one sample, D rows).
    G = Ht.mT @ Ht
    evals, evecs = torch.linalg.eigh(G[..., :rows, :rows])
    # The last `rank` columns in reverse (what slicing and flip give, in one copy).
    top = _reversed_tail(rows, rank)
    U = evecs.index_select(-1, top)
    s2 = evals.index_select(-1, top)
    # s^2 from the Gram matrix is resolved to eps * s_1^2 only, so directions
    # below that are treated as absent; 1/0 = inf is masked away too.
    s2_inv = s2.reciprocal().masked_fill_(s2 <= max(rows, n_cols) * _EPS * s2[..., :1], 0.0)
    # Ahat = U^T H2 V S^-1 with V = H1^T U S^-1, i.e. U^T (H2 H1^T) U S^-2.
    A_hat = (U.mT @ G[..., D:, :rows] @ U) * s2_inv.unsqueeze(-2)
    return torch.linalg.eigvals(A_hat)


DMD_KERNELS = ("compiled", "torch")


def _hankel_dmd_eigvals_kernel(Yt, delay, rank, kernel="compiled"):
    """:func:`_hankel_dmd_eigvals_unsorted` on the compiled kernel, where it serves.

    ``kernel="compiled"`` (decision D25 of the README) computes ``Ahat`` of
    every run in C (:mod:`koopman_place._dmd_kernel`: the same algorithm,
    equal to rounding) and falls back to the torch path without a compiler,
    for ``D * delay`` above the kernel's limit, and for any run whose
    eigen-solve did not converge; ``"torch"`` is the torch path. Same input
    contract as :func:`_hankel_dmd_eigvals_unsorted`.
    """
    T, D = Yt.shape[-2:]
    if kernel == "torch" or not _dmd_kernel.supported(D, delay, rank):
        return _hankel_dmd_eigvals_unsorted(Yt, delay, rank)
    batch = Yt.shape[:-2]
    flat = Yt.reshape(-1, T, D)
    got = _dmd_kernel.dmd_ahat(flat.numpy(), delay, rank, _TINY, _EPS)
    if got is None:
        return _hankel_dmd_eigvals_unsorted(Yt, delay, rank)
    A, redo = got
    lam = torch.linalg.eigvals(torch.from_numpy(A))
    if redo is not None:
        idx = torch.from_numpy(np.flatnonzero(redo))
        lam[idx] = _hankel_dmd_eigvals_unsorted(flat[idx], delay, rank)
    return lam.reshape(batch + (rank,))


MATCHINGS = ("nearest", "one-to-one")

# Permutation enumeration up to this many estimates; beyond, a loop over
# scipy's Hungarian solver is cheaper than K! candidate sums.
_ENUMERATE_MAX = 8
# Elements of the (batch, permutations, K) cost tensor formed at once.
_CHUNK_ELEMENTS = 1 << 22


def eigenvalue_error(target, estimated, matching="nearest"):
    """Mean distance from each target pole to its matched estimated eigenvalue.

    With ``matching="nearest"`` this is ``-r``, the negated reward of the
    paper: ``err = (1/K) sum_k min_k' |lambda_k - lambdahat_k'|``.

    Parameters
    ----------
    target : array_like or torch.Tensor, shape (K,) or (..., K)
        Target poles (complex or real).
    estimated : array_like or torch.Tensor, shape (..., K')
        Estimated eigenvalues, e.g. from :func:`hankel_dmd_eigvals`. The
        leading dimensions of `target` and `estimated` broadcast.
    matching : {"nearest", "one-to-one"}, default "nearest"
        ``"nearest"`` (the paper's): every target is matched to its nearest
        estimate independently. ``"one-to-one"``: targets are matched to
        distinct estimates by the assignment of least total distance (as
        :func:`scipy.optimize.linear_sum_assignment`); needs ``K' >= K``.

    Returns
    -------
    err : ndarray or torch.Tensor of float64, shape (...)
        A tensor if `estimated` is a tensor, else a numpy array (a 0-d
        array for unbatched inputs). Always ``>= 0``.

    Raises
    ------
    TypeError
        If an argument is not numeric.
    ValueError
        If an argument is empty along its last axis, is 0-d, holds
        non-finite values, or the leading shapes do not broadcast; if
        `matching` is unknown, or is ``"one-to-one"`` with ``K' < K``.

    Notes
    -----
    Under ``"nearest"`` one estimate may serve several targets: the error of
    the targets ``{1, 1}`` against the estimates ``{1, 0}`` is 0;
    ``"one-to-one"`` gives 0.5. The
    one-to-one error is never smaller than the nearest one.

    For ``K' <= 8`` the optimal assignment is found by enumerating all
    injective maps at once in torch (vectorised over the batch, in chunks);
    for larger ``K'`` by one :func:`scipy.optimize.linear_sum_assignment`
    call per batch element.

    Examples
    --------
    >>> eigenvalue_error([0.5j, -0.5j], [0.5j, 0.0])
    array(0.25)
    >>> eigenvalue_error([1, 1], [1, 0]), eigenvalue_error([1, 1], [1, 0], matching="one-to-one")
    (array(0.), array(0.5))
    """
    if not isinstance(matching, str) or matching not in MATCHINGS:
        raise ValueError(f"matching must be one of {MATCHINGS}, got {matching!r}")
    is_torch = isinstance(estimated, torch.Tensor)
    device = estimated.device if is_torch else None
    t = _as_complex128(target, "target")
    e = _as_complex128(estimated, "estimated")
    try:
        dist = torch.abs(t[..., :, None] - e[..., None, :])
    except RuntimeError:
        raise ValueError(f"leading shapes of target {tuple(t.shape[:-1])} and estimated "
                         f"{tuple(e.shape[:-1])} do not broadcast") from None
    if matching == "nearest":
        err = dist.min(dim=-1).values.mean(dim=-1)
    else:
        K, Kp = dist.shape[-2:]
        if Kp < K:
            raise ValueError(f"matching='one-to-one' needs at least as many estimated "
                             f"eigenvalues as targets, got {Kp} estimates for {K} targets")
        err = _assignment_cost(dist.reshape(-1, K, Kp)).reshape(dist.shape[:-2]) / K
    return _like_input(err, is_torch, device)


def _assignment_cost(dist):
    """Least total cost of assigning rows to distinct columns, per batch element ``(N, K, K')``."""
    N, K, Kp = dist.shape
    if Kp > _ENUMERATE_MAX:
        from scipy.optimize import linear_sum_assignment
        out = np.empty(N)
        for i, d in enumerate(dist.numpy()):
            r, c = linear_sum_assignment(d)
            out[i] = d[r, c].sum()
        return torch.from_numpy(out)
    perms = torch.tensor(list(itertools.permutations(range(Kp), K)), dtype=torch.long)
    rows = torch.arange(K)
    out = torch.empty(N, dtype=torch.float64)
    step = max(1, _CHUNK_ELEMENTS // (len(perms) * K))
    for s in range(0, N, step):
        out[s:s + step] = dist[s:s + step][:, rows, perms].sum(-1).min(-1).values
    return out


def _eigenvalue_error_unchecked(target, estimated, matching="nearest"):
    """:func:`eigenvalue_error` on complex128 tensors of matching batch shape, without checks."""
    dist = torch.abs(target.unsqueeze(-1) - estimated.unsqueeze(-2))
    if matching == "nearest":
        return dist.amin(dim=-1).mean(dim=-1)
    K, Kp = dist.shape[-2:]
    return _assignment_cost(dist.reshape(-1, K, Kp)).reshape(dist.shape[:-2]) / K


def _as_real_float64(x, name):
    if isinstance(x, torch.Tensor):
        if x.is_complex():
            raise TypeError(f"{name} must be real, got dtype {x.dtype}")
        return x.detach().to(device="cpu", dtype=torch.float64)
    a = np.asarray(x)
    if a.dtype.kind == "c":
        raise TypeError(f"{name} must be real, got complex values")
    if a.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be real numeric data, got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    # torch refuses to share read-only memory (np.broadcast_to views, say).
    return torch.from_numpy(a if a.flags.writeable else a.copy())


def _as_complex128(x, name):
    if isinstance(x, torch.Tensor):
        t = x.detach().to(device="cpu")
        if t.dtype == torch.bool:
            raise TypeError(f"{name} must be numeric, got dtype {t.dtype}")
        t = t.to(torch.complex128)
    else:
        a = np.asarray(x)
        if a.dtype.kind not in "iufc":
            raise TypeError(f"{name} must be real or complex numbers, got dtype {a.dtype}")
        t = torch.from_numpy(a.astype(np.complex128))
    if t.ndim == 0 or t.shape[-1] == 0:
        raise ValueError(f"{name} must hold at least one value along its last axis, "
                         f"got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite")
    return t


def _sort_eigvals(lam):
    # One lexicographic sort (numpy's lexsort is stable, like the order of
    # three stable sorts from the least to the most significant key, and a
    # fifth of their cost); torch.gather keeps any gradient of `lam`. Exact
    # conjugates have bit-identical moduli, so the imaginary part always
    # decides within a pair. Moduli within 1e-12 of the set's largest count
    # as equal, so that ties the arithmetic leaves at the rounding level
    # (0.5000000000000067 and -0.49999999999997 from one kernel, the reverse
    # from another) are broken by the next keys on every path.
    z = lam.detach().cpu().numpy()
    m = np.abs(z)
    modulus = np.round(m / np.maximum(m.max(axis=-1, keepdims=True), _TINY) * 1e12)
    idx = np.lexsort((-z.real, -z.imag, -modulus), axis=-1)
    lam = torch.gather(lam, -1, torch.from_numpy(idx).to(lam.device))
    # Adding zero turns -0.0 into +0.0, so equal results also print alike.
    return lam + 0.0


def _like_input(out, is_torch, device):
    if is_torch:
        return out.to(device)
    return out.numpy()
