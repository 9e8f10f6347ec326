"""Multi-input pole placement in torch: batched, differentiable in A, B and the free parameter G.

The gain is parametrised through the closed-loop eigenvectors (the Sylvester
parametrisation): for a real matrix ``Lam`` whose eigenvalues are the target
poles and any real ``G`` of shape ``(J, K)``, the solution ``X`` of

    A X - X Lam = B G

satisfies ``(A - B F) X = X Lam`` with ``F = G X^{-1}``, so ``A - B F`` has the
target spectrum and ``X`` is its (generalised) eigenvector matrix. ``G`` is
free: a learner can train it, and :func:`robust_gain_parameters` chooses it
at design time so that ``X`` is well conditioned.
"""

import numpy as np
import torch

from ._validation import check_pole_batch
from .acker import (_COND_LIMIT, ControllabilityError, _worst_rejected, _as_real_tensor, _check_max_cond,
                    _check_pair, _cond_2x2)

__all__ = ["place", "place_np", "robust_gain_parameters", "gain_parameters",
           "closed_loop_eigenvectors", "pole_block_form"]

_F64 = torch.float64
# The design-time optimiser: a fixed number of Adam steps from a few fixed
# starting points, so the same inputs always give the same G.
_N_STARTS = 2
_N_STEPS = 20
_LR = 0.05
_N_ROUNDS = 8
_ROUND_TOL = 0.03
_SEED = 20240611


def place(A, B, poles, *, G=None, max_cond=1e8, safe=False):
    """Multi-input state-feedback gain placing the eigenvalues of ``A - B F``.

    Parameters
    ----------
    A : torch.Tensor or array_like, shape (..., K, K)
        State matrices (real).
    B : torch.Tensor or array_like, shape (..., K, J)
        Input matrices (real), any number of inputs ``J >= 1``.
    poles : array_like or torch.Tensor, shape (K,) or (..., K)
        Target closed-loop poles, each set closed under complex conjugation.
        Repeated poles are allowed (see Notes). No gradient flows to them.
    G : torch.Tensor or array_like, shape (..., J, K), optional
        Free parameter of the gain (see Notes), in the column order of
        :func:`pole_block_form`. ``None`` (default) chooses it with
        :func:`robust_gain_parameters` for a well-conditioned closed loop.
    max_cond : float, optional
        Largest accepted condition number of the normalised closed-loop
        eigenvector matrix ``X`` (see Notes). Default 1e8.
    safe : bool, optional
        If False (default), raise :class:`ControllabilityError` when any
        element of the batch is rejected. If True, return ``(F, cond)``
        with ``F = 0`` (and zero gradient) where rejected.

    Returns
    -------
    F : torch.Tensor, shape (..., J, K)
        Gains with ``eig(A - B F) = poles``, for ``u = -F x``. The dtype is
        that of ``A``, ``B`` (and ``G``) promoted, float64 for integers.
    cond : torch.Tensor of float64, shape (...,)
        Only when ``safe=True``: the condition number of each normalised
        ``X``, ``inf`` where the Sylvester equation is singular. No gradient.

    Raises
    ------
    TypeError
        If an argument is not real numeric data, or `safe` is not a bool.
    ValueError
        If shapes do not match or broadcast, entries are not finite, or the
        poles are not ``K`` values closed under conjugation.
    ControllabilityError
        If ``safe=False`` and some element has ``cond > max_cond``: ``(A, B)``
        is (close to) uncontrollable, a target pole coincides with an
        uncontrollable or open-loop eigenvalue so that the Sylvester equation
        is singular, or the given `G` makes ``X`` near singular.

    Notes
    -----
    ``Lam`` is the real block form of the poles (:func:`pole_block_form`):
    a 1 x 1 block ``a`` per real pole and ``[[a, b], [-b, a]]`` per pair
    ``a +- ib``. The equation ``A X - X Lam = B G`` is solved in Kronecker
    form, ``(I (x) A - Lam^T (x) I) vec X = vec(B G)``, one LU of size K^2
    per element (fine for K up to about 10), and ``F = G X^{-1}`` by a
    second LU solve. Everything is float64 and differentiable in ``A``,
    ``B`` and ``G`` by autograd. With ``G=None`` the chosen ``G`` is held
    fixed for the gradient: ``dF/dA`` is the derivative at that ``G``. For
    ``J = 1`` the gain does not depend on ``G`` and equals :func:`acker`.

    **Repeated poles.** Poles that are exactly equal (after the conjugate
    symmetrisation of :func:`check_pole_batch`) and occur ``m`` times are
    placed with ``min(m, J)`` Jordan chains of as equal length as possible:
    diagonal (``m`` independent eigenvectors) when ``m <= J``, otherwise a
    Jordan structure, which is the most any gain can achieve (``A - B F -
    lam I`` has rank at least ``K - J``). If the pair cannot realise it,
    ``X`` is singular and the call is refused, never silently wrong.

    **Conditioning.** ``cond`` is the 2-norm condition number of ``X``
    after scaling each real column, and each pair ``(x1, x2)`` jointly, to
    unit norm: for distinct poles it is exactly the condition number of the
    unit-norm complex eigenvector matrix of ``A - B F``, the classical
    robustness measure of a pole placement (the bound of Bauer-Fike). It
    also bounds the accuracy: the computed spectrum is off by about
    ``eps cond``. It is large when ``(A, B)`` is close to uncontrollable.

    Examples
    --------
    >>> A = torch.tensor([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.9]], dtype=torch.float64)
    >>> B = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    >>> F = place(A, B, [0.5, 0.6, 0.7])
    >>> F.shape
    torch.Size([2, 3])
    >>> torch.linalg.eigvals(A - B @ F).real.sort().values
    tensor([0.5000, 0.6000, 0.7000], dtype=torch.float64)
    """
    A, B, dtype = _check_pair(A, B, single_input=False)
    max_cond = _check_max_cond(max_cond)
    if not isinstance(safe, bool):
        raise TypeError(f"safe must be a bool, got {type(safe).__name__}")
    K, J = A.shape[-1], B.shape[-1]
    canon = check_pole_batch(poles, n=K, name="poles")
    _batch_shape(A, B, None, canon)
    if G is None:
        with torch.no_grad():
            G = robust_gain_parameters(A, B, canon)
    else:
        G = _check_G(G, J, K)
        dtype = torch.promote_types(dtype, G.dtype) if G.dtype.is_floating_point else dtype
    Lam, W = _block_form(canon, J)
    batch = _batch_shape(A, B, G, canon)
    A, B, G = A.to(_F64), B.to(_F64), G.to(_F64)

    M = _sylvester_matrix(A, Lam)
    rhs = _vec(B @ G)
    with torch.no_grad():
        x0, info = torch.linalg.solve_ex(M, rhs)
        X0 = _unvec(x0, K)
        cond = _normalised_cond(X0, W)
        cond = torch.where(info == 0, cond, torch.inf)
        cond = torch.where(torch.isfinite(cond), cond, torch.inf).broadcast_to(batch)
        ok = (cond <= max_cond) & (cond < _COND_LIMIT)
    needs_grad = torch.is_grad_enabled() and (A.requires_grad or B.requires_grad
                                              or G.requires_grad)
    if not safe:
        if not bool(ok.all()):
            _raise_rejected(ok, cond, max_cond)
        X = _unvec(torch.linalg.solve(M, rhs), K) if needs_grad else X0
        F = torch.linalg.solve(X.mT, G.mT).mT
        return F.broadcast_to(batch + (J, K)).to(dtype)

    eye = torch.eye(K, dtype=_F64)
    zero = torch.zeros((), dtype=_F64)
    if needs_grad:
        # Rejected elements get harmless matrices before any solve, so that
        # neither the forward nor the backward pass meets a singular system.
        M = torch.where(ok[..., None, None], M, torch.eye(K * K, dtype=_F64))
        X = _unvec(torch.linalg.solve(M, torch.where(ok[..., None, None], rhs, zero)), K)
    else:
        X = X0
    X = torch.where(ok[..., None, None], X, eye)
    G = torch.where(ok[..., None, None], G, zero)
    F = torch.linalg.solve(X.mT, G.mT).mT
    return F.broadcast_to(batch + (J, K)).to(dtype), cond.clone()


def place_np(A, B, poles, *, G=None, max_cond=1e8):
    """Multi-input pole placement on numpy arrays, in python-control's argument order.

    Parameters
    ----------
    A : array_like, shape (K, K)
    B : array_like, shape (K, J)
    poles : array_like, shape (K,)
    G : array_like, shape (J, K), optional
        As in :func:`place`.
    max_cond : float, optional
        As in :func:`place`.

    Returns
    -------
    F : ndarray of float64, shape (J, K)
        Gain for ``u = -F x``.

    Raises
    ------
    TypeError, ValueError, ControllabilityError
        As :func:`place`; also ValueError if `A` or `B` is not 2-D.

    See Also
    --------
    place : the torch version, batched and differentiable.
    control.place : python-control's version (Tits-Yang).

    Examples
    --------
    >>> F = place_np([[1, 0.1], [0, 1]], [[0.005], [0.1]], [0.9, 0.8])
    >>> np.round(F, 6)
    array([[2. , 2.9]])
    """
    A = _as_real_tensor(A, "A")
    B = _as_real_tensor(B, "B")
    for name, x in (("A", A), ("B", B)):
        if x.ndim != 2:
            raise ValueError(f"{name} must be 2-D, got shape {tuple(x.shape)}")
    if G is not None:
        G = _as_real_tensor(G, "G")
        if G.ndim != 2:
            raise ValueError(f"G must be 2-D, got shape {tuple(G.shape)}")
    poles = np.asarray(poles.detach() if isinstance(poles, torch.Tensor) else poles)
    if poles.ndim != 1:
        raise ValueError(f"poles must be 1-D, got shape {poles.shape}")
    with torch.no_grad():
        F = place(A.to(_F64), B.to(_F64), poles, G=G, max_cond=max_cond)
    return F.numpy().copy()


def pole_block_form(poles, J=None):
    """Real block form ``Lam`` of a pole set, the matrix whose eigenvectors ``X`` describes.

    Parameters
    ----------
    poles : array_like, shape (..., K)
        Pole sets closed under conjugation.
    J : int, optional
        Number of inputs; it decides how repeated poles are chained (see
        :func:`place`). ``None`` means ``J = K`` (no Jordan blocks).

    Returns
    -------
    Lam : ndarray of float64, shape (..., K, K)
        Block diagonal in the canonical pole order of
        :func:`~koopman_place._validation.check_poles` (pairs first, then
        real poles): ``[[a, b], [-b, a]]`` for ``a +- ib``, ``a`` for a real
        pole, with identity blocks on the superdiagonal inside Jordan chains.

    Examples
    --------
    >>> pole_block_form([0.5, 0.1 + 0.2j, 0.1 - 0.2j])
    array([[ 0.1,  0.2,  0. ],
           [-0.2,  0.1,  0. ],
           [ 0. ,  0. ,  0.5]])
    """
    canon = check_pole_batch(poles)
    Lam, _ = _block_form(canon, canon.shape[-1] if J is None else int(J))
    return Lam.numpy()


def closed_loop_eigenvectors(A, B, poles, G):
    """The closed-loop eigenvector matrix ``X`` of ``A X - X Lam = B G`` and its condition number.

    Parameters
    ----------
    A : torch.Tensor or array_like, shape (..., K, K)
    B : torch.Tensor or array_like, shape (..., K, J)
    poles : array_like, shape (K,) or (..., K)
    G : torch.Tensor or array_like, shape (..., J, K)

    Returns
    -------
    X : torch.Tensor of float64, shape (..., K, K)
        Differentiable in `A`, `B`, `G`; ``(A - B F) X = X Lam`` for
        ``F = G X^{-1}``. Contains non-finite values where the Sylvester
        equation is singular.
    cond : torch.Tensor of float64, shape (...,)
        Condition number of ``X`` with normalised columns, as in
        :func:`place`; ``inf`` where singular. No gradient.

    Examples
    --------
    >>> X, cond = closed_loop_eigenvectors(np.diag([0.5, 0.9]), np.eye(2), [0.1, 0.2], np.eye(2))
    >>> float(cond)
    1.0
    """
    A, B, _ = _check_pair(A, B, single_input=False)
    K, J = A.shape[-1], B.shape[-1]
    G = _check_G(G, J, K)
    canon = check_pole_batch(poles, n=K, name="poles")
    Lam, W = _block_form(canon, J)
    _batch_shape(A, B, G, canon)
    A, B, G = A.to(_F64), B.to(_F64), G.to(_F64)
    x, info = torch.linalg.solve_ex(_sylvester_matrix(A, Lam), _vec(B @ G))
    X = _unvec(x, K)
    X = torch.where((info == 0)[..., None, None], X, torch.nan)
    with torch.no_grad():
        cond = _normalised_cond(X, W)
        cond = torch.where((info == 0) & torch.isfinite(cond), cond, torch.inf)
    return X, cond


def gain_parameters(A, B, F, poles):
    """The parameter ``G = F X`` that reproduces a given gain ``F`` in :func:`place`.

    Use it to start a learnable ``G`` at a known gain (for instance one from
    ``control.place``): ``place(A, B, poles, G=gain_parameters(A, B, F,
    poles))`` equals ``F`` to rounding.

    Parameters
    ----------
    A : array_like or torch.Tensor, shape (..., K, K)
    B : array_like or torch.Tensor, shape (..., K, J)
    F : array_like or torch.Tensor, shape (..., J, K)
        Gains with ``eig(A - B F) = poles`` (and, for repeated poles, the
        Jordan structure of :func:`place`).
    poles : array_like, shape (K,) or (..., K)

    Returns
    -------
    G : torch.Tensor of float64, shape (..., J, K)
        Detached (an initial value, not a function of `F`).

    Raises
    ------
    ValueError
        If shapes are wrong, or `F` does not place `poles` with that
        structure (no well-conditioned ``X`` solves ``(A - B F) X = X Lam``).

    Notes
    -----
    ``X`` is a fixed generic element of the null space of ``X -> (A - B F) X
    - X Lam`` (from an SVD of its Kronecker matrix); for distinct poles that
    is the eigenvector matrix of ``A - B F`` up to column scaling, so the
    condition number of ``X`` is that of the gain's closed loop.

    Examples
    --------
    >>> A, B = np.diag([0.5, 0.9]), np.eye(2)
    >>> F = np.array([[0.3, 0.1], [0.0, 0.6]])
    >>> G = gain_parameters(A, B, F, [0.2, 0.3])
    >>> np.allclose(place_np(A, B, [0.2, 0.3], G=G.numpy()), F)
    True
    """
    A, B, _ = _check_pair(A, B, single_input=False)
    K, J = A.shape[-1], B.shape[-1]
    F = _as_real_tensor(F, "F")
    if F.ndim < 2 or F.shape[-2:] != (J, K):
        raise ValueError(f"F must have shape (..., J, K) = (..., {J}, {K}), got {tuple(F.shape)}")
    canon = check_pole_batch(poles, n=K, name="poles")
    Lam, _ = _block_form(canon, J)
    batch = _batch_shape(A, B, F, canon)
    with torch.no_grad():
        A, B, F = A.to(_F64), B.to(_F64), F.to(_F64)
        Acl = A - B @ F
        M = _sylvester_matrix(Acl, Lam).broadcast_to(batch + (K * K, K * K))
        d = torch.from_numpy(_commutant_dim(canon, J)).broadcast_to(batch)
        Vh = torch.linalg.svd(M).Vh
        gen = torch.Generator().manual_seed(_SEED)
        w = torch.randn(K * K, 1, generator=gen, dtype=_F64)
        # Only the last d right singular vectors span the null space; the
        # rest are masked out of the fixed combination.
        idx = torch.arange(K * K)
        keep = (idx >= K * K - d[..., None]).to(_F64)
        X = _unvec(Vh.mT @ (keep[..., :, None] * w), K)
        n = torch.linalg.matrix_norm(X, ord="fro")
        X = X / torch.where(n > 0, n, 1.0)[..., None, None]
        resid = torch.linalg.matrix_norm(Acl @ X - X @ Lam, ord=2)
        scale = torch.linalg.matrix_norm(Acl, ord=2) + torch.linalg.matrix_norm(Lam, ord=2)
        svals = torch.linalg.svdvals(X)
        bad = (resid > 1e-6 * scale) | (svals[..., -1] <= 1e-12 * svals[..., 0])
        if bool(bad.any()):
            raise ValueError("F does not place these poles with the structure of place "
                             "(no invertible X solves (A - B F) X = X Lam); check that "
                             "eig(A - B F) equals poles")
        return F @ X


def robust_gain_parameters(A, B, poles):
    """Choose ``G`` so that the closed-loop eigenvector matrix is well conditioned.

    This is what :func:`place` does for ``G=None``; call it directly to
    initialise a learnable ``G``.

    Parameters
    ----------
    A : array_like or torch.Tensor, shape (..., K, K)
    B : array_like or torch.Tensor, shape (..., K, J)
    poles : array_like, shape (K,) or (..., K)

    Returns
    -------
    G : torch.Tensor of float64, shape (batch..., J, K)
        Detached.

    Notes
    -----
    It minimises ``||X_n^{-1}||_F^2``, the sum of the squared condition
    numbers of the individual eigenvalues (``X_n`` is ``X`` with normalised
    columns, so ``||X_n||_F^2 = K`` and this bounds ``cond(X_n)^2 / K``
    from above), over ``G``: Adam steps (with a hand-written gradient) on
    ``vec X = M^{-1} (I (x) B) vec G`` from two fixed starting points, in
    rounds of 20 steps; an element gets another round (at most 8) only
    while its loss still fell by more than 0.03 in the second half of the
    last one, which is what pairs with clustered poles need. The best
    iterate of each start is kept and the start with the smaller 2-norm
    condition number wins. Deterministic: the same inputs give the same
    ``G`` (and an element gets the same ``G`` alone as in a batch, to rounding).
    For ``J = 1`` the gain does not depend on ``G`` and no search is run.

    Measured (``benchmarks/bench_place.py``, 200 random pairs, n = 4..8,
    J = 2..3, distinct poles): the condition number of the closed-loop
    eigenvectors is within a factor 0.6 .. 2.1 of scipy's Tits-Yang
    (``control.place``), median 0.99.

    Examples
    --------
    >>> G = robust_gain_parameters(np.diag([0.5, 0.9]), np.eye(2), [0.1, 0.2])
    >>> G.shape
    torch.Size([2, 2])
    """
    A, B, _ = _check_pair(A, B, single_input=False)
    K, J = A.shape[-1], B.shape[-1]
    canon = check_pole_batch(poles, n=K, name="poles")
    batch = _batch_shape(A, B, None, canon)
    Lam, W = _block_form(canon, J)
    if J == 1:
        return torch.ones(batch + (1, K), dtype=_F64)
    with torch.no_grad():
        A, B = A.to(_F64), B.to(_F64)
        M = _sylvester_matrix(A, Lam)
        IB = torch.eye(K, dtype=_F64)[:, None, :, None] * B[..., None, :, None, :]
        IB = IB.reshape(B.shape[:-2] + (K * K, K * J))
        P, info = torch.linalg.solve_ex(M, IB)
        P = torch.where((info == 0)[..., None, None], P, torch.zeros((), dtype=_F64))
        # Flat batch, with the starts along their own leading axis.
        R = int(np.prod(batch, dtype=np.int64))
        P = P.broadcast_to(batch + (K * K, K * J)).reshape(1, R, K * K, K * J)
        W = W.broadcast_to(batch + (K, K)).reshape(1, R, K, K)
        gen = torch.Generator().manual_seed(_SEED)
        g0 = torch.randn(_N_STARTS, 1, K * J, generator=gen, dtype=_F64)
        g = g0.expand(_N_STARTS, R, K * J).clone()
        best_g = g.clone()
        best_loss = torch.full((_N_STARTS, R), torch.inf, dtype=_F64)
        m, v = torch.zeros_like(g), torch.zeros_like(g)
        active = torch.arange(R)
        step = 0
        for _ in range(_N_ROUNDS):
            Pa, Wa = P[:, active], W[:, active]
            ga, ma, va = g[:, active], m[:, active], v[:, active]
            bl, bg = best_loss[:, active], best_g[:, active]
            for i in range(_N_STEPS):
                if i == _N_STEPS // 2:
                    halfway = bl.amin(dim=0)
                step += 1
                loss, grad = _inverse_loss(Pa, ga, Wa, K, grad=True)
                # Adam does not descend monotonically: keep the best iterate.
                better = loss < bl
                bl = torch.where(better, loss, bl)
                bg = torch.where(better[..., None], ga, bg)
                ma.mul_(0.9).add_(grad, alpha=0.1)
                va.mul_(0.999).addcmul_(grad, grad, value=0.001)
                ga.addcdiv_(ma, (va / (1 - 0.999 ** step)).sqrt_().add_(1e-12),
                            value=-_LR / (1 - 0.9 ** step))
                # The loss is invariant to the scale of g; renormalising keeps
                # the fixed step size meaningful.
                ga.mul_(np.sqrt(K) / ga.norm(dim=-1, keepdim=True))
            loss, _ = _inverse_loss(Pa, ga, Wa, K)
            better = loss < bl
            bl = torch.where(better, loss, bl)
            bg = torch.where(better[..., None], ga, bg)
            g[:, active], m[:, active], v[:, active] = ga, ma, va
            best_loss[:, active], best_g[:, active] = bl, bg
            # Only the elements still improving in the second half of the
            # round get another: most converge in the first, clustered poles
            # can need several.
            improving = bl.amin(dim=0) < halfway - _ROUND_TOL
            active = active[improving]
            if active.numel() == 0:
                break
        # The starts are ranked by the 2-norm condition number itself, of which
        # the smooth loss is only a proxy.
        cond = _normalised_cond(_unvec((P * best_g[..., None, :]).sum(dim=-1)[..., None], K), W)
        cond = torch.where(torch.isfinite(best_loss), cond, torch.inf)
        best = cond.argmin(dim=0)
        g = best_g[best, torch.arange(R)]
        return g.reshape(batch + (K, J)).mT.contiguous()


def _mm(a, b):
    # For the tiny matrices here a broadcast product beats batched matmul.
    return (a[..., :, :, None] * b[..., None, :, :]).sum(dim=-2)


def _inverse_loss(P, g, W, K, grad=False):
    """log ||X_n^{-1}||_F^2 for vec X = P g, and its gradient in g (by hand: twice as fast).

    Works on the transpose ``Xt = X^T`` (rows are the columns of X), which
    is what the column-major ``vec X`` reshapes to without a copy.
    """
    Xt = (P * g[..., None, :]).sum(dim=-1).reshape(g.shape[:-1] + (K, K))
    n2 = (W * (Xt * Xt).sum(dim=-1)[..., None, :]).sum(dim=-1).clamp_min(1e-300)
    s = n2.rsqrt()
    Yt, info = torch.linalg.inv_ex(Xt * s[..., :, None])
    phi = (Yt * Yt).sum(dim=(-2, -1))
    good = (info == 0) & torch.isfinite(phi) & (phi > 0)
    loss = torch.where(good, phi.log(), torch.inf)
    if not grad:
        return loss, None
    # d log phi / d X_n = -2 Y^T Y Y^T / phi; then through X_n = X diag(s(X)).
    Gnt = _mm(_mm(Yt.mT, Yt), Yt.mT) * (-2 / torch.where(good, phi, 1.0))[..., None, None]
    q = (Gnt * Xt).sum(dim=-1) * s ** 3
    Gt = Gnt * s[..., :, None] - Xt * (W * q[..., None, :]).sum(dim=-1)[..., :, None]
    Gt = torch.where(good[..., None, None], Gt, torch.zeros((), dtype=_F64))
    return loss, (P * Gt.reshape(Gt.shape[:-2] + (K * K, 1))).sum(dim=-2)


def _check_G(G, J, K):
    G = _as_real_tensor(G, "G")
    if G.ndim < 2 or G.shape[-2:] != (J, K):
        raise ValueError(f"G must have shape (..., J, K) = (..., {J}, {K}) for B with J = {J} "
                         f"columns and K = {K} states, got {tuple(G.shape)}")
    if not bool(torch.isfinite(G).all()):
        raise ValueError(f"G must be finite, found {int((~torch.isfinite(G)).sum())} "
                         f"non-finite entries")
    return G


def _batch_shape(A, B, G, canon):
    shapes = [A.shape[:-2], B.shape[:-2], canon.shape[:-1]]
    if G is not None:
        shapes.append(G.shape[:-2])
    try:
        return torch.broadcast_shapes(*shapes)
    except RuntimeError:
        g = f", G {tuple(G.shape[:-2])}" if G is not None else ""
        raise ValueError(f"batch shapes of A {tuple(A.shape[:-2])}, B {tuple(B.shape[:-2])}{g} "
                         f"and poles {tuple(canon.shape[:-1])} do not broadcast") from None


def _vec(X):
    """Column-major vec as a column, (..., K, K) -> (..., K*K, 1)."""
    return X.mT.reshape(X.shape[:-2] + (-1, 1))


def _unvec(x, K):
    return x.reshape(x.shape[:-2] + (K, K)).mT


def _sylvester_matrix(A, Lam):
    """Kronecker matrix of X -> A X - X Lam on column-major vec X."""
    K = A.shape[-1]
    eye = torch.eye(K, dtype=_F64)
    left = eye[:, None, :, None] * A[..., None, :, None, :]
    right = Lam.mT[..., :, None, :, None] * eye[:, None, :]
    M = left - right
    return M.reshape(M.shape[:-4] + (K * K, K * K))


def _normalised_cond(X, W):
    """Condition number of X with real columns, and pair columns jointly, scaled to unit norm."""
    K = X.shape[-1]
    finite = torch.isfinite(X).all(dim=(-2, -1))
    X = torch.where(finite[..., None, None], X, torch.eye(K, dtype=_F64))
    big = X.abs().amax(dim=(-2, -1), keepdim=True)
    X = X / torch.where(big > 0, big, 1.0)
    n2 = (X * X).sum(dim=-2, keepdim=True) @ W
    X = X / torch.where(n2 > 0, n2, 1.0).sqrt()
    if K == 1:
        cond = torch.where(X[..., 0, 0] != 0, 1.0, torch.inf)
    elif K == 2:
        cond = _cond_2x2(X)
    else:
        s = torch.linalg.svdvals(X)
        cond = torch.where(s[..., -1] > 0, s[..., 0] / torch.where(s[..., -1] > 0, s[..., -1], 1.0),
                           torch.inf)
    return torch.where(finite, cond, torch.inf)


def _block_form(canon, J):
    """Lam (real block form with Jordan chains) and the column-pairing matrix W, as tensors.

    ``W`` is block diagonal with 1 for a real column and ``[[.5, .5], [.5,
    .5]]`` for a pair, so ``(column norms^2) @ W`` gives each column its
    (joint) normalisation.
    """
    K = canon.shape[-1]
    rows = canon.reshape(-1, K)
    R = rows.shape[0]
    Lam = np.zeros((R, K, K))
    W = np.zeros((R, K, K))
    idx = np.arange(K)
    Lam[:, idx, idx] = rows.real
    W[:, idx, idx] = 1.0
    r, i = np.nonzero(rows.imag > 0)
    Lam[r, i, i + 1] = rows.imag[r, i]
    Lam[r, i + 1, i] = -rows.imag[r, i]
    W[r, i, i] = W[r, i + 1, i + 1] = W[r, i, i + 1] = W[r, i + 1, i] = 0.5
    # Repeats sit next to each other in canonical order; only rows that have
    # one take the Python loop.
    repeated = np.zeros(R, dtype=bool)
    if K > 1:
        repeated |= np.any((rows[:, 1:] == rows[:, :-1]) & (rows[:, 1:].imag == 0), axis=1)
    if K > 2:
        repeated |= np.any((rows[:, 2:] == rows[:, :-2]) & (rows[:, :-2].imag > 0), axis=1)
    for row in np.flatnonzero(repeated):
        _add_jordan_chains(Lam[row], rows[row], J)
    shape = canon.shape[:-1] + (K, K)
    return torch.from_numpy(Lam.reshape(shape)), torch.from_numpy(W.reshape(shape))


def _pole_groups(p, J):
    """Runs of equal blocks in one canonical pole row: (first block index, size, chain lengths)."""
    K = p.shape[0]
    blocks, k = [], 0
    while k < K:
        size = 2 if p[k].imag > 0 else 1
        blocks.append((k, size, p[k]))
        k += size
    groups, b = [], 0
    while b < len(blocks):
        e = b
        while e + 1 < len(blocks) and blocks[e + 1][2] == blocks[b][2] \
                and blocks[e + 1][1] == blocks[b][1]:
            e += 1
        m = e - b + 1
        chains = min(m, J)
        lengths = [m // chains + (c < m % chains) for c in range(chains)]
        groups.append(([blk[0] for blk in blocks[b:e + 1]], blocks[b][1], lengths))
        b = e + 1
    return groups


def _add_jordan_chains(L, p, J):
    for starts, size, lengths in _pole_groups(p, J):
        t = 0
        for length in lengths:
            for u in range(t, t + length - 1):
                k0, k1 = starts[u], starts[u + 1]
                L[k0:k0 + size, k1:k1 + size] += np.eye(size)
            t += length


def _commutant_dim(canon, J):
    """Real dimension of {X : L X = X Lam} for L similar to Lam, per pole row."""
    K = canon.shape[-1]
    rows = canon.reshape(-1, K)
    out = np.empty(rows.shape[0], dtype=np.int64)
    for r, p in enumerate(rows):
        out[r] = sum(size * sum(min(a, c) for a in lengths for c in lengths)
                     for _, size, lengths in _pole_groups(p, J))
    return out.reshape(canon.shape[:-1])


def _raise_rejected(ok, cond, max_cond):
    bad, value, where = _worst_rejected(ok, cond)
    if value >= _COND_LIMIT:
        what = ("the poles cannot be placed: the closed-loop eigenvector matrix is singular "
                f"to working precision (condition number {value:.3g}); (A, B) is "
                "uncontrollable, or a target pole equals an eigenvalue of A, or G is "
                "degenerate")
    else:
        what = (f"(A, B) is too close to uncontrollable for these poles: the closed-loop "
                f"eigenvector matrix has condition number {value:.3g} > max_cond = "
                f"{max_cond:.3g}")
    raise ControllabilityError(f"{what}{where} ({int(bad.sum())} of {bad.numel()} pairs "
                               f"rejected); pass safe=True to get a masked gain and cond")
