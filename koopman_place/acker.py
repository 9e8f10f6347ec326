"""Ackermann's pole-placement formula in torch: batched, differentiable in A and B."""

import math
import numbers

import numpy as np
import torch

from ._validation import _poly_from_canonical, as_float_array, check_pole_batch

__all__ = ["acker", "acker_np", "ControllabilityError"]

# Above this condition number an LU solve in float64 has no correct digits
# left, so the pair is refused even when the caller disables the check.
_COND_LIMIT = 1.0 / np.finfo(np.float64).eps


class ControllabilityError(ValueError):
    """The pair (A, B) is uncontrollable, or too close to it for Ackermann's formula."""


def acker(A, B, poles, *, max_cond=1e8, safe=False):
    """Single-input state-feedback gain placing the eigenvalues of ``A - B F``.

    Parameters
    ----------
    A : torch.Tensor or array_like, shape (..., K, K)
        State matrices (real).
    B : torch.Tensor or array_like, shape (..., K, 1)
        Input matrices (real, one input).
    poles : array_like or torch.Tensor, shape (K,) or (..., K)
        Target closed-loop poles, each set closed under complex conjugation.
        The batch dimensions of `A`, `B` and `poles` broadcast, so one model
        can be given many targets at once. Poles are data, not parameters:
        no gradient flows to them.
    max_cond : float, optional
        Largest accepted condition number of the controllability matrix
        (see Notes). Default 1e8. ``inf`` disables the check, but a matrix
        whose condition number is not below ``1/eps`` (about 4.5e15) is
        always refused.
    safe : bool, optional
        If False (default), raise :class:`ControllabilityError` when any pair
        in the batch fails the conditioning test. If True, never raise for
        conditioning and return ``(F, cond)`` instead (see Notes).

    Returns
    -------
    F : torch.Tensor, shape (..., 1, K)
        Gains with ``eig(A - B F) = poles``, for the control law
        ``u = -F g``. The dtype is that of ``A`` and ``B`` promoted
        (float32 stays float32; integers and numpy float64 give float64);
        numpy inputs give a torch tensor (use :func:`acker_np` for numpy).
    cond : torch.Tensor of float64, shape (...,)
        Only when ``safe=True``: the condition number of each
        controllability matrix, ``inf`` where it is singular or where the
        computation overflowed. It carries no gradient.

    Raises
    ------
    TypeError
        If `A`, `B` or `poles` are not numeric, or `A`, `B` are complex.
    ValueError
        If `A` is not square, `B` is not ``(..., K, 1)`` (Ackermann's
        formula is single-input: for several inputs use
        ``control.place``), the batch shapes do not broadcast, entries are
        not finite, or the poles are not ``K`` values closed under
        conjugation.
    ControllabilityError
        If ``safe=False`` and some pair has condition number above
        `max_cond`, or the computation overflows. A subclass of ValueError.

    Notes
    -----
    ``F = e_K^T C^{-1} Delta(A)``, with ``C = [B, AB, ..., A^(K-1) B]`` and
    ``Delta(A) = A^K + beta_1 A^(K-1) + ... + beta_K I`` evaluated by
    Horner's rule, the betas from :func:`poly_from_poles`. The row
    ``z^T = e_K^T C^{-1}`` comes from one LU solve of ``C^T z = e_K``; no
    inverse is formed. Everything is computed in float64.

    **Conditioning.** ``cond`` is the 2-norm condition number (ratio of
    extreme singular values) of ``C`` after scaling each column to unit
    norm. Column scaling leaves the LU pivots, and hence the accuracy of the
    solve, unchanged, so this is the number that matters; unlike the raw
    condition number it does not grow merely because ``|A|`` is large or
    small or ``B`` is rescaled. A rank test is not enough: ``B = [1, 1e-9]^T``
    with ``A = diag(0.5, 0.9)`` has full rank but ``cond`` about 2.5e9, and
    its gain for poles ``[0.1, 0.2]`` is ``[-0.3, 1.4e9]``. The default
    ``max_cond = 1e8`` keeps about 8 of float64's 16 digits in ``F``.

    **Safe mode.** Where ``cond > max_cond``, ``cond`` is not finite, or
    ``C`` or ``Delta(A)`` overflow, the gain is set to zero (a controller
    that does nothing) and its gradient is zero; elsewhere ``F`` and its
    gradient are exactly those of the unsafe path. So ``F`` is finite for
    any finite ``A``, ``B``, and a learner can skip or damp the entries with
    large ``cond``. Gradients stay finite unless ``C`` or ``Delta(A)``
    overflow (for K = 2, entries of ``A`` and ``B`` beyond about 1e150).

    **Accuracy.** Measured on random pairs (entries N(0, 1), ``A`` scaled
    to spectral radius 0.9, ``cond < 1e3``, distinct poles spread inside the
    unit disc; 100 pairs per K): ``F`` agrees with ``control.acker`` to
    1e-13 relative, and the eigenvalues of ``A - B F`` match the poles to
    3e-11 or better for K <= 6 and 2e-10 or better for K = 7 to 10. With
    clustered random poles and ``cond`` up to 1e6 the eigenvalue error grows
    to 1e-8 .. 1e-6: ``A - B F`` is similar to a companion matrix, whose
    eigenvalues are ill-conditioned when poles cluster, so this is the
    sensitivity of the spectrum, not an error in ``F``.

    Examples
    --------
    >>> A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64)
    >>> B = torch.tensor([[0.005], [0.1]], dtype=torch.float64)
    >>> F = acker(A, B, [0.9, 0.8])
    >>> F
    tensor([[2.0000, 2.9000]], dtype=torch.float64)
    >>> torch.linalg.eigvals(A - B @ F).real.sort().values
    tensor([0.8000, 0.9000], dtype=torch.float64)

    A batch of targets for one model:

    >>> F, cond = acker(A, B, [[0.9, 0.8], [0.5, 0.5]], safe=True)
    >>> F.shape, cond.shape
    (torch.Size([2, 1, 2]), torch.Size([2]))
    """
    A, B, dtype = _check_pair(A, B)
    max_cond = _check_max_cond(max_cond)
    if not isinstance(safe, bool):
        raise TypeError(f"safe must be a bool, got {type(safe).__name__}")
    K = A.shape[-1]
    # Poles are validated (and paired) in numpy; the targets are constants.
    betas = torch.from_numpy(_poly_from_canonical(check_pole_batch(poles, n=K, name="poles")))
    try:
        batch = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2], betas.shape[:-1])
    except RuntimeError:
        raise ValueError(f"batch shapes of A {tuple(A.shape[:-2])}, B {tuple(B.shape[:-2])} "
                         f"and poles {tuple(betas.shape[:-1])} do not broadcast") from None

    A = A.to(torch.float64)
    B = B.to(torch.float64)
    if safe:
        F, cond = _acker_unchecked(A, B, betas, max_cond, batch)
        return F.to(dtype), cond
    ctrb, delta = _ctrb(A, B), _delta(A, betas)
    cond, finite = _ctrb_cond(ctrb, delta)
    ok = finite & (cond <= max_cond) & (cond < _COND_LIMIT)
    if not bool(ok.all()):
        _raise_uncontrollable(ok, cond, finite, max_cond)
    z, info = torch.linalg.solve_ex(ctrb.mT, _unit_column(K))
    if bool((info != 0).any()):
        raise ControllabilityError("the controllability matrix is singular to working precision")
    F = z.mT @ delta
    return F.broadcast_to(batch + (1, K)).to(dtype)


def _acker_unchecked(A, B, betas, max_cond, batch):
    """The safe mode of :func:`acker` without argument checks: ``(F, cond)``.

    `A`, `B` are finite float64 tensors of shapes ``(..., K, K)``, ``(..., K, 1)``,
    `betas` the float64 coefficients ``(..., K + 1)`` of the target polynomial
    (:func:`~koopman_place._validation.poly_from_poles`), `batch` their
    broadcast batch shape. A policy calls this every training step with the
    same constant poles, so it validates them and forms the betas once.
    """
    K = A.shape[-1]
    eye = _eye(K)
    ctrb, delta = _ctrb(A, B), _delta(A, betas)
    cond, finite = _ctrb_cond(ctrb, delta)
    ok = finite & (cond <= max_cond) & (cond < _COND_LIMIT)
    if ok.shape != batch:
        ok = ok.broadcast_to(batch)
    mask = ok[..., None, None]
    # Swapping the rejected matrices for harmless ones before the solve
    # keeps NaN and inf out of both the forward and the backward pass.
    ctrb = torch.where(mask, ctrb, eye)
    delta = torch.where(mask, delta, _ZERO)
    z, info = torch.linalg.solve_ex(ctrb.mT, _unit_column(K))
    F = z.mT @ delta
    # An exact zero pivot despite a finite cond is the one case left.
    F = torch.where((info == 0)[..., None, None], F, _ZERO)
    cond = torch.where(finite, cond, torch.inf)
    cond = cond.broadcast_to(batch).clone() if cond.shape != batch else cond
    if F.shape[:-2] != batch:
        F = F.broadcast_to(batch + (1, K))
    return F, cond


def _acker_forward(A, B, betas, max_cond):
    """:func:`_acker_unchecked` for same-batch inputs, plus what :func:`_acker_backward` needs.

    Forward values are bit-identical to :func:`_acker_unchecked`. Returns
    ``(F, cond, saved)``; no autograd graph is recorded by the caller's
    choice (the trainer runs it under ``torch.no_grad``).
    """
    K = A.shape[-1]
    eye = _eye(K)
    cols = [B]
    for _ in range(K - 1):
        cols.append(A @ cols[-1])
    ctrb = torch.cat(cols, dim=-1)
    horner = [A + betas[..., 1, None, None] * eye]
    for k in range(2, K + 1):
        horner.append(horner[-1] @ A + betas[..., k, None, None] * eye)
    cond, finite = _ctrb_cond(ctrb, horner[-1])
    mask = (finite & (cond <= max_cond) & (cond < _COND_LIMIT))[..., None, None]
    ctrb = torch.where(mask, ctrb, eye)
    delta = torch.where(mask, horner[-1], _ZERO)
    z, info = torch.linalg.solve_ex(ctrb.mT, _unit_column(K))
    good = mask & (info == 0)[..., None, None]
    F = torch.where(good, z.mT @ delta, _ZERO)
    cond = torch.where(finite, cond, torch.inf)
    return F, cond, (A, ctrb, delta, z, mask, good, *cols[:-1], *horner[:-1])


def _acker_backward(saved, gF):
    """Gradients ``(dA, dB)`` of ``sum(gF * F)`` for the F of :func:`_acker_forward`."""
    A, ctrb, delta, z, mask, good, *rest = saved
    K = A.shape[-1]
    cols, horner = rest[:K - 1], rest[K - 1:]
    gF = torch.where(good, gF, _ZERO)
    # F = z^T Delta, and C^T z = e_K gives dC = -z (C^-1 dz)^T.
    g_delta = torch.where(mask, z @ gF, _ZERO)
    w, _ = torch.linalg.solve_ex(ctrb, delta @ gF.mT)
    g_ctrb = torch.where(mask, -(z @ w.mT), _ZERO)
    AT = A.mT
    # Horner: D_k = D_(k-1) A + beta_k I.
    gA = torch.zeros_like(A)
    g = g_delta
    for k in range(K, 1, -1):
        gA = gA + horner[k - 2].mT @ g
        g = g @ AT
    gA = gA + g
    # Krylov columns: c_i = A c_(i-1), c_0 = B.
    gc = g_ctrb[..., K - 1:K]
    for i in range(K - 1, 0, -1):
        gA = gA + gc @ cols[i - 1].mT
        gc = g_ctrb[..., i - 1:i] + AT @ gc
    return gA, gc


def _acker2_forward(A, B, betas, max_cond):
    """K = 2 Ackermann gains in closed form, elementwise over a batch, in numpy.

    The trainer's case. `A` ``(P, 2, 2)``, `B` ``(P, 2, 1)``, `betas`
    ``(P, 3)`` float64 arrays. ``F = e_2^T C^-1 Delta(A)`` with the 2 x 2
    inverse written out, and ``cond`` as in :func:`_cond_2x2`; they agree
    with :func:`acker` to rounding. Every operation is elementwise, so a
    policy's gain does not depend on the batch it is computed in (no
    batch-of-two detour), and a few dozen numpy operations on ``(P,)``
    arrays cost less than the tensor kernels on 2 x 2 matrices.

    Returns ``(F (P, 1, 2), cond (P,), saved)``; where the pair is rejected
    (as in the safe mode of :func:`acker`) ``F`` is zero.
    """
    a00, a01, a10, a11 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
    b0, b1 = B[:, 0, 0], B[:, 1, 0]
    beta1, beta2 = betas[:, 1], betas[:, 2]
    with np.errstate(all="ignore"):
        c01 = a00 * b0 + a01 * b1
        c11 = a10 * b0 + a11 * b1
        det = b0 * c11 - c01 * b1
        d00 = a00 * a00 + a01 * a10 + beta1 * a00 + beta2
        d01 = a00 * a01 + a01 * a11 + beta1 * a01
        d10 = a10 * a00 + a11 * a10 + beta1 * a10
        d11 = a10 * a01 + a11 * a11 + beta1 * a11 + beta2
        finite = np.isfinite(c01) & np.isfinite(c11) & np.isfinite(d00) & np.isfinite(d01) \
            & np.isfinite(d10) & np.isfinite(d11)
        n0, n1 = np.hypot(b0, b1), np.hypot(c01, c11)
        # |det| of the column-normalised C, the product of its singular values.
        dn = np.abs((b0 / n0) * (c11 / n1) - (c01 / n1) * (b1 / n0))
        cond = np.where(dn > 0, (1 + np.sqrt(np.maximum(1 - dn * dn, 0))) / dn, np.inf)
        cond = np.where(finite & (n0 > 0) & (n1 > 0), cond, np.inf)
        ok = (cond <= max_cond) & (cond < _COND_LIMIT) & (det != 0)
        z0 = np.where(ok, -b1 / det, 0.0)
        z1 = np.where(ok, b0 / det, 0.0)
        F0 = np.where(ok, z0 * d00 + z1 * d10, 0.0)
        F1 = np.where(ok, z0 * d01 + z1 * d11, 0.0)
    # np.stack's layout, filled directly (np.stack costs more than the copies).
    F = np.empty((len(F0), 1, 2))
    F[:, 0, 0], F[:, 0, 1] = F0, F1
    saved = (a00, a01, a10, a11, b0, b1, beta1, c01, c11, det, d00, d01, d10, d11, z0, z1, ok)
    return F, cond, saved


def _acker2_backward(saved, gF):
    """Gradients ``(dA (P, 2, 2), dB (P, 2, 1))`` of ``sum(gF * F)`` for :func:`_acker2_forward`."""
    a00, a01, a10, a11, b0, b1, beta1, c01, c11, det, d00, d01, d10, d11, z0, z1, ok = saved
    g0 = np.where(ok, gF[:, 0, 0], 0.0)
    g1 = np.where(ok, gF[:, 0, 1], 0.0)
    safe_det = np.where(ok, det, 1.0)
    # F_j = z0 d0j + z1 d1j
    gz0 = g0 * d00 + g1 * d01
    gz1 = g0 * d10 + g1 * d11
    gd00, gd01, gd10, gd11 = z0 * g0, z0 * g1, z1 * g0, z1 * g1
    # z = (-b1, b0) / det, det = b0 c11 - c01 b1
    gdet = -(gz0 * z0 + gz1 * z1) / safe_det
    gb1 = -gz0 / safe_det - gdet * c01
    gb0 = gz1 / safe_det + gdet * c11
    gc11 = gdet * b0
    gc01 = -gdet * b1
    # c01 = a00 b0 + a01 b1, c11 = a10 b0 + a11 b1
    gb0 = gb0 + gc01 * a00 + gc11 * a10
    gb1 = gb1 + gc01 * a01 + gc11 * a11
    trace = a00 + a11 + beta1
    ga00 = gc01 * b0 + gd00 * (2 * a00 + beta1) + gd01 * a01 + gd10 * a10
    ga01 = gc01 * b1 + gd00 * a10 + gd01 * trace + gd11 * a10
    ga10 = gc11 * b0 + gd00 * a01 + gd10 * trace + gd11 * a01
    ga11 = gc11 * b1 + gd01 * a01 + gd10 * a10 + gd11 * (2 * a11 + beta1)
    gA = np.empty((len(ga00), 2, 2))
    gA[:, 0, 0], gA[:, 0, 1], gA[:, 1, 0], gA[:, 1, 1] = ga00, ga01, ga10, ga11
    gB = np.empty((len(gb0), 2, 1))
    gB[:, 0, 0], gB[:, 1, 0] = gb0, gb1
    return gA, gB


class _AckerFast(torch.autograd.Function):
    """:func:`_acker_forward` as one autograd node with the hand-written :func:`_acker_backward`.

    The trainer differentiates the gain at every step, and for K = 2 the
    autograd graph of the formula (some twenty nodes on 2 x 2 matrices)
    costs far more than its arithmetic. Forward values are bit-identical to
    :func:`_acker_unchecked`; gradients agree with its autograd to rounding.
    Inputs share one batch shape (no broadcasting); first-order only.
    """

    @staticmethod
    def forward(ctx, A, B, betas, max_cond):
        F, cond, saved = _acker_forward(A, B, betas, max_cond)
        ctx.save_for_backward(*saved)
        ctx.mark_non_differentiable(cond)
        return F, cond

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gF, _gcond):
        gA, gB = _acker_backward(ctx.saved_tensors, gF)
        return gA, gB, None, None


def _acker_fast(A, B, betas, max_cond):
    """``(F, cond)`` of :func:`acker`'s safe mode for same-batch float64 `A`, `B`, `betas`."""
    return _AckerFast.apply(A, B, betas, max_cond)


_ZERO = torch.zeros((), dtype=torch.float64)
_EYES = {}
_UNITS = {}


def _eye(K):
    # Cached constants: never written to, so sharing them is safe.
    if K not in _EYES:
        _EYES[K] = torch.eye(K, dtype=torch.float64)
    return _EYES[K]


def _unit_column(K):
    """``e_K``, the last unit vector as a ``(K, 1)`` column."""
    if K not in _UNITS:
        e = torch.zeros(K, 1, dtype=torch.float64)
        e[-1] = 1.0
        _UNITS[K] = e
    return _UNITS[K]


def _delta(A, betas):
    """``Delta(A) = A^K + beta_1 A^(K-1) + ... + beta_K I`` by Horner's rule."""
    K = A.shape[-1]
    eye = _eye(K)
    delta = A + betas[..., 1, None, None] * eye
    for k in range(2, K + 1):
        delta = delta @ A + betas[..., k, None, None] * eye
    return delta


def acker_np(A, B, poles, *, max_cond=1e8):
    """Ackermann's formula on numpy arrays, in python-control's argument order.

    Parameters
    ----------
    A : array_like, shape (K, K) or (..., K, K)
    B : array_like, shape (K, 1) or (..., K, 1)
    poles : array_like, shape (K,) or (..., K)
    max_cond : float, optional
        As in :func:`acker`.

    Returns
    -------
    F : ndarray of float64, shape (1, K) or (..., 1, K)
        Gain for ``u = -F x``, 2-D for 2-D inputs.

    Raises
    ------
    TypeError, ValueError, ControllabilityError
        As :func:`acker`.

    See Also
    --------
    acker : the torch version, batched and differentiable.
    control.acker : python-control's version (rank test only).

    Examples
    --------
    >>> acker_np([[1, 0.1], [0, 1]], [[0.005], [0.1]], [0.9, 0.8])
    array([[2. , 2.9]])
    """
    A = as_float_array(A, "A")
    B = as_float_array(B, "B")
    with torch.no_grad():
        F = acker(torch.from_numpy(A), torch.from_numpy(B), poles, max_cond=max_cond)
    return F.numpy().copy()


def _check_pair(A, B, single_input=True):
    A = _as_real_tensor(A, "A")
    B = _as_real_tensor(B, "B")
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"A must be square with shape (..., K, K), got {tuple(A.shape)}")
    K = A.shape[-1]
    if K == 0:
        raise ValueError("A must be at least 1 x 1, got an empty matrix")
    if B.ndim < 2 or B.shape[-2] != K:
        cols = "1" if single_input else "J"
        raise ValueError(f"B must have shape (..., K, {cols}) with K = {K} rows like A, "
                         f"got {tuple(B.shape)}")
    if not single_input and B.shape[-1] == 0:
        raise ValueError("B must have at least one column (input), got shape "
                         f"{tuple(B.shape)}")
    if single_input and B.shape[-1] != 1:
        raise ValueError(f"B has {B.shape[-1]} columns, but Ackermann's formula is "
                         f"single-input (B must be (..., K, 1)); for several inputs use "
                         f"control.place")
    for name, x in (("A", A), ("B", B)):
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} must be finite, found "
                             f"{int((~torch.isfinite(x)).sum())} non-finite entries")
    dtype = torch.promote_types(A.dtype, B.dtype)
    if not dtype.is_floating_point:
        dtype = torch.float64
    return A, B, dtype


def _as_real_tensor(x, name):
    if not isinstance(x, torch.Tensor):
        a = np.asarray(x)
        if a.dtype.kind not in "biufc":
            raise TypeError(f"{name} must be real numeric data, got dtype {a.dtype}")
        x = torch.from_numpy(a) if a.dtype.kind != "b" else torch.from_numpy(a.astype(np.float64))
    if x.is_complex():
        raise TypeError(f"{name} must be real, got dtype {x.dtype}")
    if x.dtype == torch.bool:
        x = x.to(torch.float64)
    return x


def _check_max_cond(max_cond):
    if isinstance(max_cond, bool) or not isinstance(max_cond, numbers.Real):
        raise TypeError(f"max_cond must be a number, got {type(max_cond).__name__}")
    if math.isnan(max_cond) or max_cond < 1:
        raise ValueError(f"max_cond must be >= 1 (a condition number), got {max_cond}")
    return float(max_cond)


def _ctrb(A, B):
    cols = [B]
    for _ in range(A.shape[-1] - 1):
        cols.append(A @ cols[-1])
    return torch.cat(torch.broadcast_tensors(*cols), dim=-1)


def _ctrb_cond(ctrb, delta):
    """Column-equilibrated 2-norm condition number of C, and where C, Delta are finite."""
    with torch.no_grad():
        finite = torch.isfinite(ctrb).all(dim=(-2, -1))
        fin_delta = torch.isfinite(delta).all(dim=(-2, -1))
        one = torch.ones((), dtype=ctrb.dtype)
        c = torch.where(finite[..., None, None], ctrb, torch.zeros((), dtype=ctrb.dtype))
        # Dividing by the largest entry first keeps the squares from overflowing.
        big = c.abs().amax(dim=-2, keepdim=True)
        c = c / torch.where(big > 0, big, one)
        norms = (c * c).sum(dim=-2, keepdim=True).sqrt()
        c = c / torch.where(norms > 0, norms, one)
        if c.shape[-1] == 2:
            cond = _cond_2x2(c)
        else:
            s = torch.linalg.svdvals(c)
            smax, smin = s[..., 0], s[..., -1]
            cond = torch.where(smin > 0, smax / torch.where(smin > 0, smin, one),
                               torch.full_like(smax, torch.inf))
        finite, fin_delta = torch.broadcast_tensors(finite, fin_delta)
        cond = cond.broadcast_to(finite.shape)
    return cond, finite & fin_delta


def _cond_2x2(c):
    """s_max / s_min of 2 x 2 matrices in closed form.

    K = 2 is the trainer's case, and a batched LAPACK SVD of many 2 x 2
    matrices costs more than the rest of the formula. With
    ``f = s1^2 + s2^2`` and ``d = s1 s2 = |det|``, ``s1 / s2 = s1^2 / d =
    (f + sqrt(f^2 - 4 d^2)) / (2 d)``, free of cancellation where it matters
    (small ``d``).
    """
    f = (c * c).sum(dim=(-2, -1))
    d = (c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] * c[..., 1, 0]).abs()
    root = (f * f - 4 * d * d).clamp_min(0).sqrt()
    return torch.where(d > 0, (f + root) / (2 * torch.where(d > 0, d, 1.0)),
                       torch.full_like(f, torch.inf))


def _worst_rejected(ok, cond):
    """The rejected mask, the worst rejected condition number and where it is, for error messages."""
    bad = ~ok
    worst = torch.where(bad, cond, torch.zeros_like(cond))
    flat = int(torch.argmax(worst.reshape(-1)))
    index = tuple(int(i) for i in np.unravel_index(flat, tuple(cond.shape))) if cond.ndim else ()
    where = f" at batch index {index}" if index else ""
    return bad, float(cond.reshape(-1)[flat]), where


def _raise_uncontrollable(ok, cond, finite, max_cond):
    if not bool(finite.all()):
        raise ControllabilityError("the controllability matrix or Delta(A) overflowed; "
                                   "rescale A and B")
    bad, value, where = _worst_rejected(ok, cond)
    if value >= _COND_LIMIT:
        what = ("(A, B) is not controllable: the controllability matrix is singular to "
                f"working precision (condition number {value:.3g})")
    else:
        what = (f"(A, B) is too close to uncontrollable: the controllability matrix has "
                f"condition number {value:.3g} > max_cond = {max_cond:.3g}")
    raise ControllabilityError(f"{what}{where} ({int(bad.sum())} of {bad.numel()} pairs "
                               f"rejected); pass safe=True to get a masked gain and cond")
