"""Scaling laws (Eqs 11-19) and the exact references they rest on
(../shared/reference/verification.md): Graetz series, Leveque constant,
annulus.  Pure numbers, no FEniCSx."""

import math

import numpy as np
import pytest

from capillary import scaling as sc

# verification.md, section 2: lambda_n, G_n (Brown 1960)
TABLE = [(2.70436442, 0.74877456), (6.67903145, 0.54382796), (10.67337954, 0.46286106),
         (14.67107846, 0.41541845), (18.66987186, 0.38291919)]
# verification.md: x*, theta_m, mean Nusselt (converged series, 5 digits)
THETA = [(0.001, 0.94032, 15.384), (0.005, 0.83622, 8.943), (0.01, 0.75111, 7.155), (0.02, 0.62803, 5.815),
         (0.05, 0.39530, 4.641), (0.1, 0.18971, 4.156), (0.2, 0.04393, 3.906)]


def test_graetz_eigen_matches_table():
    lam, G = sc.graetz_eigen(60)
    for (l_ref, g_ref), l, g in zip(TABLE, lam, G):
        assert l == pytest.approx(l_ref, abs=2e-7)
        assert g == pytest.approx(g_ref, abs=2e-7)
    # large-n asymptote lambda_n ~ 4 n + 8/3 (n from 0)
    n = np.arange(60)
    assert np.max(np.abs(lam[30:] - (4 * n[30:] + 8 / 3))) < 1e-3


def test_graetz_theta_m_table():
    for x, th, nu in THETA:
        assert sc.graetz_theta_m(x) == pytest.approx(th, abs=1e-5)
        assert sc.graetz_nusselt_mean(x) == pytest.approx(nu, rel=2e-4)
    # theta_m(0) = 8 sum G/lambda^2 = 1 (the series' normalisation), decreasing
    assert sc.graetz_theta_m(0.0) == pytest.approx(1.0, abs=2e-3)  # slow tail at x* = 0
    xs = np.logspace(-3, 0, 20)
    assert np.all(np.diff(sc.graetz_theta_m(xs)) < 0)


def test_graetz_limits():
    lam, _ = sc.graetz_eigen(5)
    # fully developed mean Nusselt number tends to lambda_1^2 / 2 = 3.65679
    assert lam[0] ** 2 / 2 == pytest.approx(3.65679, abs=1e-5)
    assert sc.graetz_nusselt_mean(5.0) == pytest.approx(3.65679 + math.log(8 * TABLE[0][1] / lam[0] ** 2) / -20,
                                                        rel=1e-6)
    # Leveque: Nu_m -> 1.6151 x*^(-1/3) for small x* (asymptote, ~2 % at x* = 1e-3)
    assert sc.graetz_nusselt_mean(1e-3) == pytest.approx(1.6151 * 1e-3 ** (-1 / 3), rel=0.05)


def test_alpha_and_leveque_consistency():
    assert sc.ALPHA == pytest.approx(5.49944, abs=1e-5)
    # Eq (12) equals B Q c (1 - theta_m) with the Leveque theta_m = exp(-4 x* Nu_m) ~ 4 x* Nu_m
    D, B, L, R0, mu, c = 1.7e3, 141.0, 100.0, 5.0, 1e-3, 2.24e-12
    R = sc.poiseuille_resistance(mu, L, R0)
    dP = 50.0
    Q = dP / R
    x = sc.graetz_x_star(D, L, B, Q)
    leveque = B * Q * c * 4 * x * 1.6151 * x ** (-1 / 3)
    assert sc.n_flow_leveque(c, D, B, dP, L, R) == pytest.approx(leveque, rel=2e-4)


def test_flow_regression_limits():
    D, B, L, R, c = 1.7e3, 141.0, 100.0, 4e-4, 2.24e-12
    small, large = 1e-8, 1e8
    assert sc.n_flow_regression(c, D, B, small, L, R) == pytest.approx(sc.n_flow_equilibrated(c, B, small, R),
                                                                      rel=1e-4)
    assert sc.n_flow_regression(c, D, B, large, L, R) == pytest.approx(sc.n_flow_leveque(c, D, B, large, L, R),
                                                                      rel=1e-3)


def test_graetz_n_flow_limits():
    D, B, L, c = 1.7e3, 141.0, 100.0, 2.24e-12
    # small Q: the blood leaves saturated (Eq 13)
    Q = 1.0
    assert sc.graetz_n_flow(D, L, B, Q, c) == pytest.approx(B * Q * c, rel=1e-12)
    # 0 < N_flow < B Q c
    Q = 2e3
    assert 0 < sc.graetz_n_flow(D, L, B, Q, c) < B * Q * c


def test_annulus():
    D, L, c, R0, d = 1.7e3, 100.0, 2.24e-12, 5.0, 10.0
    exact = sc.n_max_annulus_exact(D, L, c, R0, d)
    assert exact == pytest.approx(2 * math.pi * D * L * c / math.log(3.0), rel=1e-14)
    assert sc.n_max_annulus(D, 2 * math.pi * R0 * L, c, R0, d) == pytest.approx(exact, rel=1e-14)
    with pytest.raises(ValueError, match="d must be"):
        sc.n_max_annulus_exact(D, L, c, R0, -1.0)


def test_regression_and_wall_concentration():
    assert sc.n_regression(1e-9, 1.0) == pytest.approx(1e-9, rel=1e-8)   # flow-limited
    assert sc.n_regression(1e9, 1.0) == pytest.approx(1.0, rel=1e-8)     # saturation at N_max
    assert sc.c_inner(2.0, 0.25, 1.0) == pytest.approx(1.5)


def test_peclet_and_radius():
    # Poiseuille: u_max = 2 U_mean, so B u_max R0 / D = B U_mean (2 R0) / D (the Graetz Pe)
    B, D, R0, U = 141.0, 1.7e3, 5.0, 100.0
    assert sc.peclet_eff(B, 2 * U, R0, D) == pytest.approx(B * U * 2 * R0 / D)
    assert sc.equivalent_radius(math.pi * 25 * 10, 10) == pytest.approx(5.0)
    assert sc.poiseuille_resistance(1e-3, 100.0, 5.0) == pytest.approx(8e-1 / (math.pi * 625))
