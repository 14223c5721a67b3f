"""Fetal O2-haemoglobin law (Eqs 2-6): the Hill curve's least-squares slope
reproduces the paper's K = 0.019 / mmHg within 5 %, its linearisation is the
paper's B = 141, and the local enhancement dq/dc is the derivative of the
advected quantity.  Pure numbers (the Newton solve is in test_transport.py)."""

import math

import numpy as np
import pytest

from capillary import hemoglobin as hb


def test_hill_slope_reproduces_K():
    K = hb.least_squares_slope(hb.HillCurve(P50=20.0, n=2.6))
    assert abs(K / hb.K_PAPER - 1) < 0.05, K
    # exact for the linear law: K = 3 int P (K P) / P_max^3
    assert hb.least_squares_slope(hb.LinearCurve()) == pytest.approx(hb.K_PAPER, rel=1e-12)


def test_hill_curve():
    c = hb.HillCurve()
    assert float(c.S(20.0)) == pytest.approx(0.5, rel=1e-14)
    P = np.linspace(0, 100, 1001)
    assert np.all(np.diff(c.S(P)) > 0) and c.S(0.0) == 0.0 and float(c.S(1e6)) == pytest.approx(1.0)
    # dS is the derivative of S
    Pm = np.array([5.0, 20.0, 52.5])
    fd = (c.S(Pm + 1e-5) - c.S(Pm - 1e-5)) / 2e-5
    assert np.allclose(c.dS(Pm), fd, rtol=1e-7)
    with pytest.raises(ValueError, match="P50"):
        hb.HillCurve(P50=-1.0)


def test_linearisation_is_paper_B():
    law = hb.HaemoglobinLaw(curve=hb.LinearCurve())
    # B = 1 + c_max K k_hn / rho_bl (Eq 6) = 141, at every c
    assert law.small_concentration_B() == pytest.approx(hb.B_PAPER, rel=1e-14)
    c = np.array([0.0, 1e-12, 2.24e-12])
    assert np.allclose(law.q(c), hb.B_PAPER * c, rtol=1e-14)
    # c_max ~ 9.8 mol/m^3: the O2 capacity of blood with ~ 16.5 g/dL Hb
    assert law.c_max_mol_m3 == pytest.approx(140 / (0.019 * 750), rel=1e-12)
    assert 9.0 < law.c_max_mol_m3 < 10.5
    # Henry: 0.07 mol/m^3 = 2.24e-12 ug/um^3 <-> 52.5 mmHg
    assert law.henry * 2.24e-12 == pytest.approx(52.5, rel=1e-14)


def test_hill_enhancement():
    law = hb.HaemoglobinLaw()
    c = np.array([0.3e-12, 1.0e-12, 2.24e-12])
    fd = (law.q(c * (1 + 1e-6)) - law.q(c * (1 - 1e-6))) / (2e-6 * c)
    assert np.allclose(law.enhancement(c), fd, rtol=1e-6)
    # S'(0) = 0 for n > 1: no enhancement at c = 0; the enhancement peaks near P50
    assert law.small_concentration_B() == pytest.approx(1.0)
    P = np.linspace(1, 60, 600)
    assert abs(P[np.argmax(law.enhancement(P / law.henry))] - 20.0 * ((2.6 - 1) / (2.6 + 1)) ** (1 / 2.6)) < 0.2
    # the secant q(c_mat)/c_mat at 52.5 mmHg is of the order of B (within 10 %)
    assert float(law.q(2.24e-12) / 2.24e-12) == pytest.approx(hb.B_PAPER, rel=0.1)
    assert math.isfinite(law.c_max)
