"""Pole specifications in engineering terms: damping, natural frequency, settling time, overshoot.

:func:`poles_from_spec` turns a second-order specification into the
discrete-time target set that :func:`koopman_place.design_pole_placement`
takes, through ``z = exp(s dt)``; :func:`spec_from_poles` goes back.

The formulas are the standard ones for the dominant pair of a second-order
system ``s^2 + 2 zeta wn s + wn^2``:

- poles ``s = -zeta wn +- j wn sqrt(1 - zeta^2)``;
- percent overshoot ``OS = 100 exp(-pi zeta / sqrt(1 - zeta^2))``;
- settling time (envelope criterion) ``ts = -ln(tol) / (zeta wn)``: the time
  after which the decay envelope ``exp(-zeta wn t)`` stays below the
  fraction `tol` of its start. With the default 2 % this is
  ``3.91 / (zeta wn)``, the exact form of the textbook ``4 / (zeta wn)``;
  5 % gives ``3.00 / (zeta wn)``.
"""

import dataclasses
import math
import numbers

import numpy as np

from ._validation import check_poles, warn_unstable

__all__ = ["poles_from_spec", "spec_from_poles", "PoleSpec"]


@dataclasses.dataclass(frozen=True)
class PoleSpec:
    """What a discrete-time pole set means in engineering terms (:func:`spec_from_poles`).

    The scalar fields describe the *dominant* pole: the one of largest
    modulus ``|z|``, i.e. the slowest decay (ties go to the larger angle, the
    oscillatory pole; a conjugate pair is described by its ``Im > 0``
    member).

    Attributes
    ----------
    poles : numpy.ndarray of complex, shape (K,)
        The discrete-time set, in the canonical order of
        :func:`koopman_place._validation.check_poles`.
    s_poles : numpy.ndarray of complex, shape (K,)
        Continuous-time equivalents ``log(z) / dt`` (principal branch,
        ``|Im s| <= pi / dt``); ``-inf`` for ``z = 0``.
    dt : float
        Sample time [s].
    dominant : complex
        The dominant discrete pole ``z``.
    magnitude, angle : float
        ``|z|`` and ``arg z`` [rad] of the dominant pole (the paper's form
        ``(|lambda|, arg lambda)``); ``angle >= 0``.
    zeta : float
        Damping ratio ``-Re(s) / |s|`` of the dominant pole: 1 for a
        positive real ``z`` below 1 (no oscillation), 0 on the unit circle,
        negative outside it, and NaN for ``z = 1`` (``s = 0``).
    wn : float
        Natural frequency ``|s|`` [rad/s]; 0 for ``z = 1``, inf for ``z = 0``.
    damped_frequency : float
        ``Im(s) = angle / dt`` [rad/s], the oscillation frequency.
    settling_time : float
        ``-ln(settling_tol) / (zeta wn) = -ln(settling_tol) dt / -ln|z|`` [s];
        inf on or outside the unit circle, 0 for a deadbeat ``z = 0``. For a
        real pole it is the settling time of the first-order decay.
    settling_steps : float
        ``settling_time / dt``, in samples.
    overshoot : float
        Percent overshoot ``100 exp(-pi zeta / sqrt(1 - zeta^2))`` of the
        dominant pair: 0 for a real positive pole (``zeta = 1``), 100 on the
        unit circle, inf outside it (the response grows). A negative real
        ``z`` has no real continuous-time equivalent: its principal
        logarithm oscillates at the Nyquist frequency ``pi / dt``, and its
        zeta and overshoot are those of that complex ``s``.
    settling_tol : float
        Settling band used for `settling_time`, a fraction (0.02 = 2 %).
    """

    poles: np.ndarray
    s_poles: np.ndarray
    dt: float
    dominant: complex
    magnitude: float
    angle: float
    zeta: float
    wn: float
    damped_frequency: float
    settling_time: float
    settling_steps: float
    overshoot: float
    settling_tol: float

    def __str__(self):
        z = self.dominant
        return (f"|z| = {self.magnitude:.4g}, arg z = {self.angle:.4g} rad "
                f"(z = {z.real:.4g}{z.imag:+.4g}j); zeta = {self.zeta:.4g}, "
                f"wn = {self.wn:.4g} rad/s, ts({100 * self.settling_tol:g}%) = "
                f"{self.settling_time:.4g} s, overshoot = {self.overshoot:.4g} %")


def poles_from_spec(*, zeta=None, wn=None, settling_time=None, overshoot=None, dt=None,
                    s_poles=None, magnitude=None, angle=None, settling_tol=0.02):
    """Discrete-time target poles from a damping / frequency / time-domain specification.

    Give one of three forms:

    1. A second-order specification: exactly two of `zeta`, `wn`,
       `settling_time` and `overshoot` (not both `zeta` and `overshoot`,
       which both fix the damping), and `dt`. The pair
       ``s = -zeta wn +- j wn sqrt(1 - zeta^2)`` (a real double pole
       ``-wn`` for ``zeta = 1``) is mapped to ``z = exp(s dt)``.
    2. Continuous-time poles `s_poles` (any number, conjugate-closed) and
       `dt`: ``z = exp(s dt)``.
    3. The paper's form ``lambda = magnitude * exp(1j * angle)``: the set
       ``{lambda, conj(lambda)}``, which is the real double pole
       ``{magnitude, magnitude}`` for ``angle = 0`` (``{1, 1}`` for the
       paper's target ``lambda = 1``). `dt` is not needed.

    Parameters
    ----------
    zeta : float, optional
        Damping ratio, in (0, 1].
    wn : float, optional
        Natural frequency [rad/s], > 0.
    settling_time : float, optional
        Settling time [s], > 0, by the envelope criterion
        ``ts = -ln(settling_tol) / (zeta wn)`` (see Notes).
    overshoot : float, optional
        Percent overshoot of the step response, in (0, 100).
    dt : float
        Sample time [s], > 0 (for instance ``plant.dt``). Required by forms
        1 and 2.
    s_poles : array_like of complex, optional
        Continuous-time poles, closed under complex conjugation.
    magnitude : float, optional
        ``|lambda|`` > 0 of the discrete pole (form 3).
    angle : float, optional
        ``arg lambda`` [rad] of the discrete pole, in [-pi, pi] (form 3);
        the sign does not matter, the set is conjugate-closed.
    settling_tol : float, default 0.02
        Settling band as a fraction, in (0, 1): 0.02 is the 2 % criterion.

    Returns
    -------
    poles : numpy.ndarray of complex, shape (K,)
        The discrete-time target set, conjugate-closed, in canonical order
        (upper member of a pair first). K = 2 for forms 1 and 3.

    Raises
    ------
    TypeError
        If an argument is not a real number (complex for `s_poles`), or the
        combination of arguments is not one of the three forms.
    ValueError
        If a value is out of range: ``zeta`` not in (0, 1], ``wn``,
        ``settling_time``, ``dt`` or ``magnitude`` not positive,
        ``overshoot`` not in (0, 100), ``settling_tol`` not in (0, 1),
        ``angle`` not in [-pi, pi], a non-finite value, a specification whose
        damping ratio leaves (0, 1] (``wn`` with ``settling_time``), or
        continuous poles at or above the Nyquist frequency
        ``|Im s| >= pi / dt``, which ``z = exp(s dt)`` would alias.

    See Also
    --------
    spec_from_poles : the inverse.
    koopman_place.design_pole_placement : takes the returned set.

    Warns
    -----
    UserWarning
        "unstable target" when a pole lies outside the unit circle
        (``magnitude > 1``, or continuous poles with a positive real part).

    Notes
    -----
    Overshoot fixes the damping ratio,
    ``zeta = -ln(OS/100) / sqrt(pi^2 + ln^2(OS/100))``; settling time fixes
    the decay rate ``zeta wn = -ln(settling_tol) / ts``. These are the exact
    second-order relations, without the rules of thumb (``4 / (zeta wn)``
    is the 2 % rule rounded from ``-ln 0.02 = 3.912``). The discrete pole
    then lies at ``|z| = exp(-zeta wn dt)``, ``arg z = wn sqrt(1 - zeta^2) dt``.

    Examples
    --------
    >>> import numpy as np
    >>> from koopman_place.specs import poles_from_spec
    >>> np.round(poles_from_spec(zeta=0.2, wn=2.0, dt=0.1), 4)
    array([0.9424+0.1871j, 0.9424-0.1871j])
    >>> np.round(poles_from_spec(settling_time=5.0, overshoot=10.0, dt=0.1), 4)
    array([0.9195+0.0985j, 0.9195-0.0985j])
    >>> np.round(poles_from_spec(magnitude=0.96, angle=0.2), 4)   # the paper's 0.96 e^{0.2i}
    array([0.9409+0.1907j, 0.9409-0.1907j])
    >>> poles_from_spec(magnitude=1.0, angle=0.0)                  # the paper's target 1
    array([1.+0.j, 1.+0.j])
    """
    given = {k: v for k, v in dict(zeta=zeta, wn=wn, settling_time=settling_time,
                                   overshoot=overshoot, s_poles=s_poles, magnitude=magnitude,
                                   angle=angle).items() if v is not None}
    second_order = {"zeta", "wn", "settling_time", "overshoot"}
    paper_form = {"magnitude", "angle"}
    tol = _real(settling_tol, "settling_tol")
    if not 0.0 < tol < 1.0:
        raise ValueError(f"settling_tol must be in (0, 1) (0.02 = the 2% criterion), got {tol}")

    if paper_form & set(given):
        if set(given) != paper_form:
            raise TypeError(_form_message(given, "magnitude and angle go together, alone"))
        m = _positive(magnitude, "magnitude")
        a = _real(angle, "angle")
        if abs(a) > math.pi:
            raise ValueError(f"angle must be in [-pi, pi] rad, got {a}")
        if dt is not None:
            _positive(dt, "dt")
        lam = m * np.exp(1j * a)
        # Angles 0 and pi are real double poles; exp(1j pi) leaves an Im of 1e-16.
        if a == 0.0 or abs(a) == math.pi:
            lam = complex(m * math.cos(a), 0.0)
        out = check_poles([lam, np.conj(lam)], name="poles")
        warn_unstable(out, "poles_from_spec(magnitude=...)")
        return out

    if dt is None:
        raise TypeError("dt (the sample time, e.g. plant.dt) is required to map continuous-time "
                        "specifications to discrete poles z = exp(s dt)")
    dt = _positive(dt, "dt")

    if "s_poles" in given:
        if len(given) != 1:
            raise TypeError(_form_message(given, "s_poles goes alone (with dt)"))
        s = check_poles(s_poles, name="s_poles")
        _check_nyquist(np.abs(s.imag), dt, "s_poles")
        out = _discretise(s, dt)
        warn_unstable(out, "poles_from_spec(s_poles=...)")
        return out

    spec = set(given) & second_order
    if len(spec) != 2 or {"zeta", "overshoot"} <= spec:
        raise TypeError(_form_message(
            given, "give exactly two of zeta, wn, settling_time, overshoot (not both zeta and "
                   "overshoot), or s_poles, or magnitude and angle"))
    if zeta is not None:
        z_ = _real(zeta, "zeta")
        if not 0.0 < z_ <= 1.0:
            raise ValueError(f"zeta must be in (0, 1], got {z_} (for an undamped target on the "
                             f"unit circle use magnitude=1, angle=...)")
        zeta = z_
    if overshoot is not None:
        os_ = _real(overshoot, "overshoot")
        if not 0.0 < os_ < 100.0:
            raise ValueError(f"overshoot must be a percentage in (0, 100), got {os_} (for no "
                             f"overshoot use zeta=1)")
        log_os = math.log(os_ / 100.0)
        zeta = -log_os / math.hypot(math.pi, log_os)
    if wn is not None:
        wn = _positive(wn, "wn")
    if settling_time is not None:
        sigma = -math.log(tol) / _positive(settling_time, "settling_time")
        if wn is None:
            wn = sigma / zeta
        else:
            zeta = sigma / wn
            if zeta > 1.0:
                raise ValueError(
                    f"settling_time={settling_time} with wn={wn} needs zeta = "
                    f"-ln({tol}) / (ts wn) = {zeta:.4g} > 1; an underdamped pair settles no "
                    f"faster than ts = -ln(tol) / wn = {-math.log(tol) / wn:.4g} s")
    wd = wn * math.sqrt(max(0.0, 1.0 - zeta * zeta))
    _check_nyquist(np.array([wd]), dt, "the damped frequency wn sqrt(1 - zeta^2)")
    # Build the pair from polar coordinates so that zeta = 1 gives an exact
    # real double pole and the conjugate is exact.
    r, theta = math.exp(-zeta * wn * dt), wd * dt
    lam = complex(r * math.cos(theta), r * math.sin(theta)) if theta > 0 else complex(r, 0.0)
    return check_poles([lam, lam.conjugate()], name="poles")


def spec_from_poles(poles, dt, settling_tol=0.02):
    """Damping, natural frequency, settling time and overshoot of a discrete pole set.

    The inverse of :func:`poles_from_spec`, like MATLAB's ``damp`` plus
    ``stepinfo``'s second-order estimates: ``s = log(z) / dt``, then the
    second-order formulas on the dominant pole (largest ``|z|``).

    Parameters
    ----------
    poles : array_like of complex, shape (K,)
        Discrete-time poles, closed under complex conjugation (for instance
        ``ctrl.poles`` or ``numpy.linalg.eigvals(ctrl.A - ctrl.B @ ctrl.F)``).
    dt : float
        Sample time [s], > 0.
    settling_tol : float, default 0.02
        Settling band as a fraction, in (0, 1).

    Returns
    -------
    PoleSpec
        A frozen dataclass; see :class:`PoleSpec` for the conventions of
        real, marginal and deadbeat poles (``dataclasses.asdict`` gives a
        dict).

    Raises
    ------
    TypeError
        If `poles` is not numeric, or `dt` not a real number.
    ValueError
        If `poles` is not conjugate-closed or not finite, ``dt <= 0``, or
        `settling_tol` is not in (0, 1).

    Examples
    --------
    >>> from koopman_place.specs import poles_from_spec, spec_from_poles
    >>> spec = spec_from_poles(poles_from_spec(zeta=0.2, wn=2.0, dt=0.1), dt=0.1)
    >>> round(spec.zeta, 6), round(spec.wn, 6)
    (0.2, 2.0)
    >>> round(spec.overshoot, 1), round(spec.settling_time, 2)
    (52.7, 9.78)
    >>> spec = spec_from_poles([0.96 * np.exp(0.2j), 0.96 * np.exp(-0.2j)], dt=0.1)
    >>> round(spec.zeta, 3), round(spec.wn, 3)
    (0.2, 2.041)
    """
    z = check_poles(poles, name="poles")
    dt = _positive(dt, "dt")
    tol = _real(settling_tol, "settling_tol")
    if not 0.0 < tol < 1.0:
        raise ValueError(f"settling_tol must be in (0, 1) (0.02 = the 2% criterion), got {tol}")
    mag = np.abs(z)
    # |exp(1j a)| is 1 only to rounding; a pole that close to the unit circle
    # is on it (zeta = 0, no settling), not one with a settling time of 1e17 s.
    mag = np.where(np.abs(mag - 1.0) <= 8 * np.finfo(float).eps, 1.0, mag)
    s = np.full(z.shape, complex(-np.inf, 0.0))
    live = mag > 0
    s[live] = (np.log(mag[live]) + 1j * np.angle(z[live])) / dt
    # Dominant: largest |z|, then the larger angle; a pair by its upper member.
    order = np.lexsort((-z.imag, -np.abs(np.angle(z)), -mag))
    k = int(order[0])
    zd, sd = complex(z[k]), complex(s[k])
    m = float(mag[k])
    if m == 0.0:
        zeta, wn, ts, os_ = 1.0, math.inf, 0.0, 0.0
    else:
        sigma, wd = -sd.real, abs(sd.imag)
        wn = abs(sd)
        zeta = sigma / wn + 0.0 if wn > 0 else math.nan     # + 0.0: no -0.0
        ts = -math.log(tol) / sigma if sigma > 0 else math.inf
        if wn == 0.0:
            os_ = math.nan
        elif sigma < 0:
            os_ = math.inf
        elif wd == 0.0:
            os_ = 0.0
        else:
            os_ = 100.0 * math.exp(-math.pi * sigma / wd)
    return PoleSpec(poles=z, s_poles=s, dt=dt, dominant=zd, magnitude=m,
                    angle=abs(float(np.angle(zd))), zeta=float(zeta), wn=float(wn),
                    damped_frequency=abs(sd.imag) if m > 0 else 0.0, settling_time=float(ts),
                    settling_steps=float(ts) / dt, overshoot=float(os_), settling_tol=tol)


# ----------------------------------------------------------------- helpers

def _real(x, name):
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "iuf":
            x = x.item()
        else:
            raise TypeError(f"{name} must be a real number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    return x


def _positive(x, name):
    x = _real(x, name)
    if x <= 0:
        raise ValueError(f"{name} must be positive, got {x}")
    return x


def _check_nyquist(wd, dt, what):
    nyquist = math.pi / dt
    if np.any(wd >= nyquist):
        raise ValueError(f"{what} reaches {float(np.max(wd)):.4g} rad/s, at or above the "
                         f"Nyquist frequency pi/dt = {nyquist:.4g} rad/s: z = exp(s dt) would "
                         f"alias it; use a smaller dt or a slower specification")


def _discretise(s, dt):
    z = np.exp(s * dt)
    # exp maps a real s to a real z and conjugates to conjugates; restore the
    # exactness that rounding in exp can lose.
    return check_poles(z, name="poles")


def _form_message(given, hint):
    names = ", ".join(sorted(given)) or "nothing"
    return f"poles_from_spec() got {names}: {hint}"
