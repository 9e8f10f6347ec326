"""Pole specifications: damping / frequency / settling / overshoot <-> discrete target poles."""

import math

import numpy as np
import pytest

from koopman_place.specs import PoleSpec, poles_from_spec, spec_from_poles

DT = 0.1


def _pair(z):
    return np.array([z, np.conj(z)])


def test_zeta_wn_maps_through_exp_s_dt():
    zeta, wn = 0.2, 2.0
    s = -zeta * wn + 1j * wn * math.sqrt(1 - zeta**2)
    poles = poles_from_spec(zeta=zeta, wn=wn, dt=DT)
    np.testing.assert_allclose(poles, _pair(np.exp(s * DT)), rtol=0, atol=1e-15)
    assert poles[0].imag > 0 and poles[1] == np.conj(poles[0])      # exact conjugates


def test_critically_damped_is_a_real_double_pole():
    poles = poles_from_spec(zeta=1.0, wn=3.0, dt=DT)
    np.testing.assert_array_equal(poles, [np.exp(-0.3), np.exp(-0.3)])
    assert np.all(poles.imag == 0)


@pytest.mark.parametrize("zeta, wn", [(0.05, 0.5), (0.2, 2.0), (0.5, 2.0), (0.9, 10.0), (1.0, 4.0)])
def test_round_trip_zeta_wn(zeta, wn):
    spec = spec_from_poles(poles_from_spec(zeta=zeta, wn=wn, dt=DT), dt=DT)
    assert spec.zeta == pytest.approx(zeta, rel=1e-12)
    assert spec.wn == pytest.approx(wn, rel=1e-12)
    assert spec.settling_time == pytest.approx(-math.log(0.02) / (zeta * wn), rel=1e-12)
    expected_os = 0.0 if zeta == 1 else 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert spec.overshoot == pytest.approx(expected_os, rel=1e-10, abs=1e-12)


@pytest.mark.parametrize("ts, os_, tol", [(10.0, 30.0, 0.02), (5.0, 10.0, 0.02), (3.0, 1.0, 0.05)])
def test_round_trip_settling_time_and_overshoot(ts, os_, tol):
    poles = poles_from_spec(settling_time=ts, overshoot=os_, dt=DT, settling_tol=tol)
    spec = spec_from_poles(poles, dt=DT, settling_tol=tol)
    assert spec.settling_time == pytest.approx(ts, rel=1e-12)
    assert spec.overshoot == pytest.approx(os_, rel=1e-10)
    # The analytic values: zeta from the overshoot, zeta wn from the settling time.
    L = math.log(os_ / 100)
    assert spec.zeta == pytest.approx(-L / math.sqrt(math.pi**2 + L**2), rel=1e-12)
    assert spec.zeta * spec.wn == pytest.approx(-math.log(tol) / ts, rel=1e-12)


def test_mixed_forms_agree():
    zeta, wn = 0.3, 1.5
    ref = poles_from_spec(zeta=zeta, wn=wn, dt=DT)
    ts = -math.log(0.02) / (zeta * wn)
    os_ = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    for kw in (dict(zeta=zeta, settling_time=ts), dict(overshoot=os_, wn=wn),
               dict(wn=wn, settling_time=ts), dict(overshoot=os_, settling_time=ts)):
        np.testing.assert_allclose(poles_from_spec(dt=DT, **kw), ref, rtol=1e-12, err_msg=str(kw))


def test_settling_criterion_4_over_sigma_is_the_rounded_2_percent_rule():
    spec = spec_from_poles(poles_from_spec(zeta=0.5, wn=2.0, dt=DT), dt=DT)
    assert spec.settling_time == pytest.approx(3.912 / 1.0, rel=1e-3)    # -ln 0.02 / (zeta wn)
    assert spec_from_poles(spec.poles, DT, settling_tol=0.05).settling_time == pytest.approx(
        -math.log(0.05), rel=1e-12)


def test_s_poles_form():
    s = np.array([-0.2 + 2j, -0.2 - 2j, -1.0])
    poles = poles_from_spec(s_poles=s, dt=DT)
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(np.exp(s * DT)),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.sort_complex(spec_from_poles(poles, DT).s_poles),
                               np.sort_complex(s), rtol=1e-12)


@pytest.mark.parametrize("m, a", [(0.96, 0.2), (0.92, 0.2), (1.0, 0.1), (1.0, 0.3)])
def test_paper_form(m, a):
    poles = poles_from_spec(magnitude=m, angle=a)
    np.testing.assert_allclose(poles, _pair(m * np.exp(1j * a)), rtol=0, atol=1e-15)
    spec = spec_from_poles(poles, dt=DT)
    assert spec.magnitude == pytest.approx(m, rel=1e-14)
    assert spec.angle == pytest.approx(a, rel=1e-14)
    assert spec.wn == pytest.approx(math.hypot(math.log(m), a) / DT, rel=1e-12)
    np.testing.assert_allclose(poles_from_spec(magnitude=m, angle=-a), poles, atol=0)


def test_paper_form_angle_zero_is_a_real_double_pole():
    np.testing.assert_array_equal(poles_from_spec(magnitude=1.0, angle=0.0), [1.0, 1.0])
    np.testing.assert_array_equal(poles_from_spec(magnitude=0.9, angle=0.0, dt=DT), [0.9, 0.9])
    np.testing.assert_array_equal(poles_from_spec(magnitude=0.5, angle=math.pi), [-0.5, -0.5])


def test_spec_of_special_poles():
    on_circle = spec_from_poles(_pair(np.exp(0.2j)), dt=DT)
    assert on_circle.zeta == 0.0 and on_circle.settling_time == math.inf
    assert on_circle.overshoot == 100.0 and on_circle.wn == pytest.approx(2.0)
    one = spec_from_poles([1.0, 1.0], dt=DT)
    assert one.wn == 0.0 and math.isnan(one.zeta) and one.settling_time == math.inf
    real = spec_from_poles([0.5, 0.9], dt=DT)             # dominant: the slower, 0.9
    assert real.dominant == 0.9 and real.zeta == 1.0 and real.overshoot == 0.0
    assert real.settling_time == pytest.approx(math.log(0.02) / math.log(0.9) * DT)
    deadbeat = spec_from_poles([0.0, 0.0], dt=DT)
    assert deadbeat.settling_time == 0.0 and deadbeat.wn == math.inf
    unstable = spec_from_poles(_pair(1.05 * np.exp(0.1j)), dt=DT)
    assert unstable.zeta < 0 and unstable.overshoot == math.inf
    assert isinstance(unstable, PoleSpec) and "zeta" in str(unstable)


def test_dominant_pole_of_a_mixed_set():
    pair = poles_from_spec(zeta=0.3, wn=1.0, dt=DT)
    spec = spec_from_poles(np.concatenate([pair, [0.5]]), dt=DT)
    assert spec.dominant == pair[0]
    assert spec.zeta == pytest.approx(0.3)


# ------------------------------------------------------------ bad specs

@pytest.mark.parametrize("zeta", [0.0, -0.1, 1.01, 2.0])
def test_zeta_outside_0_1_is_refused(zeta):
    with pytest.raises(ValueError, match="zeta"):
        poles_from_spec(zeta=zeta, wn=1.0, dt=DT)


@pytest.mark.parametrize("wn", [0.0, -1.0])
def test_nonpositive_wn_is_refused(wn):
    with pytest.raises(ValueError, match="wn"):
        poles_from_spec(zeta=0.5, wn=wn, dt=DT)


@pytest.mark.parametrize("dt", [0.0, -0.1])
def test_nonpositive_dt_is_refused(dt):
    with pytest.raises(ValueError, match="dt"):
        poles_from_spec(zeta=0.5, wn=1.0, dt=dt)
    with pytest.raises(ValueError, match="dt"):
        spec_from_poles([0.5, 0.5], dt=dt)


@pytest.mark.parametrize("kw, match", [
    (dict(zeta=math.nan, wn=1.0), "zeta"),
    (dict(zeta=0.5, wn=math.inf), "wn"),
    (dict(overshoot=0.0, wn=1.0), "overshoot"),
    (dict(overshoot=100.0, wn=1.0), "overshoot"),
    (dict(overshoot=-5.0, wn=1.0), "overshoot"),
    (dict(zeta=0.5, settling_time=0.0), "settling_time"),
    (dict(zeta=0.5, wn=1.0, settling_tol=1.5), "settling_tol"),
    (dict(wn=1.0, settling_time=1.0), "zeta"),                 # needs zeta = 3.9 > 1
    (dict(zeta=0.1, wn=40.0), "Nyquist"),                     # wd dt > pi
    (dict(s_poles=[-1 + 40j, -1 - 40j]), "Nyquist"),
    (dict(s_poles=[-1 + 1j]), "conjugat"),
])
def test_bad_values_raise_value_error(kw, match):
    with pytest.raises(ValueError, match=match):
        poles_from_spec(dt=DT, **kw)


@pytest.mark.parametrize("kw, match", [
    (dict(magnitude=0.0, angle=0.1), "magnitude"),
    (dict(magnitude=0.9, angle=4.0), "angle"),
    (dict(magnitude=0.9, angle=0.1, dt=-1.0), "dt"),
])
def test_bad_paper_form_raises_value_error(kw, match):
    with pytest.raises(ValueError, match=match):
        poles_from_spec(**kw)


@pytest.mark.parametrize("kw", [
    dict(),                                                   # nothing
    dict(zeta=0.5, dt=DT),                                    # one of two
    dict(zeta=0.5, overshoot=10.0, dt=DT),                    # both fix the damping
    dict(zeta=0.5, wn=1.0, settling_time=3.0, dt=DT),         # three
    dict(zeta=0.5, wn=1.0),                                   # no dt
    dict(s_poles=[-1.0], zeta=0.5, dt=DT),
    dict(magnitude=0.9, dt=DT),
    dict(magnitude=0.9, angle=0.1, zeta=0.5),
    dict(zeta="0.5", wn=1.0, dt=DT),
    dict(zeta=0.5, wn=1.0, dt=True),
])
def test_inconsistent_or_missing_arguments_raise_type_error(kw):
    with pytest.raises(TypeError):
        poles_from_spec(**kw)


def test_spec_from_poles_refuses_unpaired_poles():
    with pytest.raises(ValueError, match="conjugat"):
        spec_from_poles([0.9 + 0.1j, 0.5], dt=DT)
