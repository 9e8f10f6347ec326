"""Argument checks shared by the whole package: pole sets, float arrays and integers."""

import math
import numbers
import warnings

import numpy as np

__all__ = ["check_poles", "check_pole_batch", "poly_from_poles", "complete_pole_set",
           "check_hankel_rank",
           "as_float_array", "as_positive_int", "as_seed", "check_factor", "warn_unstable",
           "POLE_RTOL"]

#: Largest seed numpy and torch both accept.
MAX_SEED = 2**63 - 1

#: Relative tolerance for deciding that a pole is real, or that two poles are a
#: complex-conjugate pair: ``|Im p| <= POLE_RTOL |p|`` and
#: ``|p - conj(q)| <= POLE_RTOL max(|p|, |q|)``.
POLE_RTOL = 1e-8


def check_poles(poles, n=None, name="poles"):
    """Check a pole set and return it with exact conjugate symmetry.

    Parameters
    ----------
    poles : array_like or torch.Tensor, shape (K,)
        Real or complex poles. The set must be closed under complex
        conjugation, multiplicities included, as for MATLAB's ``place``.
    n : int, optional
        Required number of poles.
    name : str, optional
        Name of the argument, used in error messages.

    Returns
    -------
    poles : ndarray of complex128, shape (K,)
        The same set in canonical order (see Notes), with every real pole's
        imaginary part set to 0 and every partner replaced by the exact
        conjugate of its upper-half-plane member.

    Raises
    ------
    TypeError
        If `poles` is not numeric.
    ValueError
        If `poles` is not 1-D, is empty, holds non-finite values, is not
        closed under conjugation, or does not hold `n` values.

    Notes
    -----
    A pole ``p`` is real when ``|Im p| <= 1e-8 |p|``; ``p`` and ``q`` are
    partners when ``|p - conj(q)| <= 1e-8 max(|p|, |q|)``. Partners are
    matched greedily, nearest first.

    The canonical order is: the complex pairs first, each as
    ``(p, conj(p))`` with ``Im p > 0``, by descending real part and then by
    descending imaginary part; then the real poles in descending order.
    The order depends only on the set, not on the order of the input.

    Examples
    --------
    >>> check_poles([0.5, 0.9 - 0.1j, 0.9 + 0.1j])
    array([0.9+0.1j, 0.9-0.1j, 0.5+0.j ])
    """
    p = _as_pole_array(poles, name)
    if p.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {p.shape}")
    return check_pole_batch(p, n=n, name=name)


def check_pole_batch(poles, n=None, name="poles"):
    """Check a batch of pole sets, each row closed under conjugation.

    Parameters
    ----------
    poles : array_like or torch.Tensor, shape (..., K)
        A batch of pole sets, one along the last axis.
    n : int, optional
        Required number of poles per set, ``K``.
    name : str, optional
        Name of the argument, used in error messages.

    Returns
    -------
    poles : ndarray of complex128, shape (..., K)
        Each set in the canonical order of :func:`check_poles`, with exact
        conjugate symmetry.

    Raises
    ------
    TypeError
        If `poles` is not numeric.
    ValueError
        As :func:`check_poles`; the message gives the index of the first
        offending pole.

    Examples
    --------
    >>> check_pole_batch([[1, 1], [0.5j, -0.5j]])
    array([[1.+0.j , 1.+0.j ],
           [0.+0.5j, 0.-0.5j]])
    """
    p = _as_pole_array(poles, name)
    if p.ndim == 0 or p.shape[-1] == 0:
        raise ValueError(f"{name} must hold at least one pole along its last axis, "
                         f"got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(p))[0])
        raise ValueError(f"{name} must be finite, got {name}{list(bad)} = {p[bad]}")
    K = p.shape[-1]
    if n is not None and K != n:
        raise ValueError(f"{name}: expected {n} poles, got {K}")
    batch_shape = p.shape[:-1]
    rows = p.reshape(-1, K)
    return _canonical_pole_rows(rows, name, batch_shape).reshape(p.shape)


def poly_from_poles(poles):
    """Real monic polynomial with the given roots.

    Parameters
    ----------
    poles : array_like or torch.Tensor, shape (..., K)
        Pole sets closed under conjugation (checked by
        :func:`check_pole_batch`).

    Returns
    -------
    coeffs : ndarray of float64, shape (..., K + 1)
        ``[1, beta_1, ..., beta_K]`` such that
        ``prod_k (s - lambda_k) = s^K + beta_1 s^(K-1) + ... + beta_K``.

    Notes
    -----
    The product is built by convolving real factors: ``s^2 - 2 Re(p) s +
    |p|^2`` for each conjugate pair, ``s^2 - (a + b) s + a b`` for two real
    poles, and ``s - a`` for a last real pole, so the coefficients are real
    by construction rather than by dropping an imaginary part.

    Examples
    --------
    >>> poly_from_poles([1j, -1j, 2])
    array([ 1., -2.,  1., -2.])
    """
    return _poly_from_canonical(check_pole_batch(poles))


def complete_pole_set(poles, n, extra_poles=None, label="the design"):
    """The target poles completed to the ``n`` poles of an ``n``-dimensional model.

    A model with more states than target poles needs ``n - K`` more poles.
    By default they are real, at half the largest target modulus, so they
    decay faster than the targets and Hankel DMD of rank ``K`` sees the
    targets.

    Parameters
    ----------
    poles : array_like, shape (K,)
        Target poles, closed under conjugation.
    n : int
        Dimension of the model, the number of poles to place.
    extra_poles : array_like, shape (n - K,), optional
        The additional poles, closed under conjugation. Default: ``n - K``
        copies of ``0.5 max |poles|``.
    label : str, optional
        Names the caller in error messages.

    Returns
    -------
    ndarray of complex128, shape (n,)
        Targets and extra poles in the canonical order of :func:`check_poles`.

    Raises
    ------
    ValueError
        If there are more than `n` target poles, or targets and `extra_poles`
        do not add up to `n` poles, or a set is not conjugate-closed.

    Examples
    --------
    >>> complete_pole_set([0.8j, -0.8j], 3)
    array([0. +0.8j, 0. -0.8j, 0.4+0.j ])
    """
    n = as_positive_int(n, "n")
    poles = check_poles(poles)
    K = len(poles)
    if extra_poles is None:
        if K > n:
            raise ValueError(f"{label} places poles on an {n}-dimensional model, so it takes "
                             f"at most {n} poles, got {K}")
        extra = np.full(n - K, 0.5 * np.max(np.abs(poles)), dtype=complex)
    elif np.size(extra_poles) == 0:
        extra = np.zeros(0, dtype=complex)
    else:
        extra = check_poles(extra_poles, name="extra_poles")
    full = np.concatenate([poles, extra])
    if len(full) != n:
        raise ValueError(f"{label} needs {n} poles for its {n}-dimensional model: got "
                         f"{K} target poles and {len(extra)} extra_poles")
    return check_poles(full, n=n, name="poles + extra_poles")


def check_hankel_rank(K, D, delay, T):
    """Raise unless runs of ``T`` samples of ``D`` outputs give a rank-``K`` Hankel DMD at `delay`.

    Every method scores its runs by Hankel DMD of rank ``K`` (the reward, the
    validation and the evaluation), which needs ``K <= min(D * delay, T - delay)``.
    """
    if K > min(D * delay, T - delay):
        raise ValueError(f"{K} poles need a Hankel matrix of rank K: min(D * delay, T - delay) = "
                         f"min({D} * {delay}, {T} - {delay}) = {min(D * delay, T - delay)} is "
                         f"less; raise T or delay, or place fewer poles")


def as_float_array(x, name, ndim=None, min_ndim=None):
    """Convert an argument to a finite float64 array, naming it in errors.

    Parameters
    ----------
    x : array_like or torch.Tensor
        Real numbers.
    name : str
        Name of the argument, used in error messages.
    ndim : int, optional
        Required number of dimensions.
    min_ndim : int, optional
        Minimum number of dimensions.

    Returns
    -------
    x : ndarray of float64

    Raises
    ------
    TypeError
        If `x` is not real numeric data.
    ValueError
        If `x` has the wrong number of dimensions or non-finite entries.

    Examples
    --------
    >>> as_float_array([[1, 2]], "B", ndim=2)
    array([[1., 2.]])
    """
    a = _to_numpy(x)
    if a.dtype.kind == "c":
        raise TypeError(f"{name} must be real, got complex values")
    if a.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be real numeric data, got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {a.shape}")
    if min_ndim is not None and a.ndim < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dimensions, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, found {np.count_nonzero(~np.isfinite(a))} "
                         f"non-finite entries")
    return a


def as_positive_int(x, name):
    """Check that an argument is a positive integer and return it as ``int``.

    Raises
    ------
    TypeError
        If `x` is not an integer (``bool`` is refused).
    ValueError
        If `x` is not positive.

    Examples
    --------
    >>> as_positive_int(5, "delay")
    5
    """
    if isinstance(x, bool) or not isinstance(x, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(x).__name__}")
    if x <= 0:
        raise ValueError(f"{name} must be positive, got {x}")
    return int(x)


def _to_numpy(x):
    # torch is optional here so that the numpy-only helpers stay importable
    # without it; tensors are recognised by duck typing.
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"could not convert {type(x).__name__} to an array: {exc}") from None


def _as_pole_array(poles, name):
    p = _to_numpy(poles)
    if p.dtype.kind not in "iufc":
        raise TypeError(f"{name} must be real or complex numbers, got dtype {p.dtype}")
    return p.astype(np.complex128, copy=False)


def _canonical_pole_rows(p, name, batch_shape):
    """Match conjugate partners row by row and return the rows in canonical order.

    The loop runs over pole positions, never over rows, so a batch of many
    small sets (the trainer's case) costs a handful of array operations.
    """
    if p.shape[1] == 2:
        return _canonical_pole_pairs(p, name, batch_shape)
    return _canonical_pole_rows_general(p, name, batch_shape)


def _canonical_pole_pairs(p, name, batch_shape):
    """The K = 2 case of _canonical_pole_rows, the trainer's, without the matching loop."""
    re, im = p.real, p.imag
    mag2 = re * re + im * im
    is_real = im * im <= POLE_RTOL**2 * mag2
    both_real = is_real[:, 0] & is_real[:, 1]
    # A non-real row needs one pole in each half-plane, the two within tolerance.
    close = ((re[:, 0] - re[:, 1])**2 + (im[:, 0] + im[:, 1])**2
             <= POLE_RTOL**2 * np.maximum(mag2[:, 0], mag2[:, 1]))
    paired = ~is_real[:, 0] & ~is_real[:, 1] & (im[:, 0] * im[:, 1] < 0) & close
    bad = ~(both_real | paired)
    if np.any(bad):
        r = int(np.argmax(bad))
        # Name the pole the general matcher would: the first upper one, else
        # the first non-real one.
        upper = ~is_real[r] & (im[r] > 0)
        i = int(np.argmax(upper)) if upper.any() else int(np.argmax(~is_real[r]))
        _raise_unpaired(p, name, batch_shape, r, i)
    up = np.where(im[:, 0] > 0, p[:, 0], p[:, 1])
    first = np.where(paired, up, np.maximum(re[:, 0], re[:, 1]) + 0j)
    second = np.where(paired, np.conj(up), np.minimum(re[:, 0], re[:, 1]) + 0j)
    return np.stack([first, second], axis=-1)


def _canonical_pole_rows_general(p, name, batch_shape):
    n_rows, K = p.shape
    re, im = p.real, p.imag
    mag2 = re * re + im * im
    is_real = im * im <= POLE_RTOL**2 * mag2
    upper = ~is_real & (im > 0)
    available = ~is_real & (im < 0)
    # Squared distance from p_i to conj(p_j), against a tolerance relative to both.
    dist2 = (re[:, :, None] - re[:, None, :])**2 + (im[:, :, None] + im[:, None, :])**2
    tol2 = POLE_RTOL**2 * np.maximum(mag2[:, :, None], mag2[:, None, :])
    partner = np.full((n_rows, K), -1)
    for i in range(K):
        rows = np.flatnonzero(upper[:, i])
        if rows.size == 0:
            continue
        cost = np.where(available[rows], dist2[rows, i, :], np.inf)
        j = np.argmin(cost, axis=1)
        found = cost[np.arange(rows.size), j] <= tol2[rows, i, j]
        if not found.all():
            _raise_unpaired(p, name, batch_shape, int(rows[np.argmin(found)]), i)
        available[rows, j] = False
        partner[rows, i] = j
    if np.any(available):
        r, i = (int(v) for v in np.argwhere(available)[0])
        _raise_unpaired(p, name, batch_shape, r, i)

    # Exact symmetry: real poles lose their imaginary part, and each partner
    # becomes the exact conjugate of its upper member.
    out = np.where(is_real, p.real + 0j, p)
    pair_id = np.where(is_real, K, np.arange(K)[None, :])
    r_idx, i_idx = np.nonzero(partner >= 0)
    j_idx = partner[r_idx, i_idx]
    out[r_idx, j_idx] = np.conj(out[r_idx, i_idx])
    pair_id[r_idx, j_idx] = i_idx
    # pair_id keeps repeated pairs adjacent, so consecutive entries are always
    # (p, conj p) or two reals -- what _poly_from_canonical relies on.
    order = np.lexsort((-out.imag, np.where(is_real, 0, pair_id), -np.abs(out.imag),
                        -out.real, is_real), axis=-1)
    return np.take_along_axis(out, order, axis=-1)


def _raise_unpaired(p, name, batch_shape, row, i):
    index = list(np.unravel_index(row, batch_shape)) if batch_shape else []
    index = [int(v) for v in index] + [i]
    raise ValueError(f"{name} must be closed under complex conjugation: "
                     f"{name}{index} = {p[row, i]} has no conjugate partner")


def _poly_from_canonical(p):
    """Coefficients of prod (s - p_k) for sets already in canonical order."""
    K = p.shape[-1]
    a, b = p[..., 0:K - 1:2], p[..., 1:K:2]
    # For a conjugate pair these are 2 Re p and |p|^2 up to rounding, and the
    # imaginary parts cancel exactly; for two reals they are a + b and a b.
    lin = -(a + b).real
    const = (a * b).real
    coeffs = np.zeros(p.shape[:-1] + (K + 1,))
    coeffs[..., 0] = 1.0
    deg = 0
    for m in range(K // 2):
        c = coeffs[..., :deg + 1].copy()
        coeffs[..., 1:deg + 2] += lin[..., m, None] * c
        coeffs[..., 2:deg + 3] += const[..., m, None] * c
        deg += 2
    if K % 2:
        c = coeffs[..., :deg + 1].copy()
        coeffs[..., 1:deg + 2] -= p[..., -1, None].real * c
    return coeffs


def check_factor(value, name, low, high=None, low_open=False):
    """`value` as a finite float in ``[low, high]`` (``(low, high]`` with `low_open`; no upper
    bound when `high` is None), else a TypeError or ValueError naming `name`.

    The one check of the backtrack factors and learning-rate decays of the
    trainers and of :class:`~koopman_place.DesignOptions`.

    Examples
    --------
    >>> check_factor(10, "backtrack", 1, low_open=True)
    10.0
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not (math.isfinite(v) and (v > low if low_open else v >= low)
            and (high is None or v <= high)):
        interval = f"{'(' if low_open else '['}{low:g}, " + ("inf)" if high is None else f"{high:g}]")
        raise ValueError(f"{name} must be finite and in {interval}, got {value}")
    return v


def as_seed(seed, name="seed"):
    """Check an integer seed in ``[0, 2**63 - 1]`` (what numpy and torch both accept).

    Raises
    ------
    TypeError
        If `seed` is not an int (``bool`` is refused).
    ValueError
        If `seed` is negative or above ``2**63 - 1``.

    Examples
    --------
    >>> as_seed(3)
    3
    """
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(seed).__name__} {seed!r}")
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"{name} must lie in [0, 2**63 - 1] (numpy and torch seeds), got {seed}")
    return int(seed)


def warn_unstable(poles, name="poles", stacklevel=3):
    """Warn (``UserWarning``) when a discrete-time target lies outside the unit circle."""
    p = np.asarray(poles, dtype=complex)
    outside = np.abs(p) > 1.0 + 1e-12
    if np.any(outside):
        warnings.warn(f"unstable target: {name} has {int(outside.sum())} pole(s) outside the unit "
                      f"circle (max |z| = {np.abs(p).max():.6g}); the closed loop is asked to "
                      f"diverge", UserWarning, stacklevel=stacklevel)
