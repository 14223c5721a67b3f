"""Graetz series and the scaling formulas the dilation model compares with.

Pure functions of numbers (floor 2, beside ``capillary/scaling.py``).  Written
for the dilation study while ``capillary/scaling.py`` did not exist on main;
the lead may merge these into it.

Graetz problem (verification.md section 2): fully developed Poiseuille flow of
flow rate Q enters with c = 0 a tube whose wall is held at c_w; axial
diffusion neglected.  With the advection enhancement B (Eq 6) the effective
diffusivity is D/B and::

    x*       = pi D x / (4 B Q)
    theta_m  = 8 sum_n (G_n / lambda_n^2) exp(-2 lambda_n^2 x*)
    N_flow   = B Q c_w (1 - theta_m(x*))

The first five (lambda_n, G_n) are the tabulated values (Brown 1960, as in
verification.md); from n = 6 on the asymptotic forms lambda_n = 4n + 8/3 and
G_n = 1.01276 lambda_n^(-1/3) (Sellars, Tribus & Klein 1956; n from 0) are
used, which reproduce the reference theta_m table to < 1e-4.
"""

from __future__ import annotations

import math

import numpy as np

_LAMBDA = (2.70436442, 6.67903145, 10.67337954, 14.67107846, 18.66987186)
_G = (0.74877456, 0.54382796, 0.46286106, 0.41541845, 0.38291919)

#: Leveque constant of Eq (12): alpha = (12 pi^2)^(1/3) / Gamma(4/3)
ALPHA = (12.0 * math.pi**2) ** (1.0 / 3.0) / math.gamma(4.0 / 3.0)


def graetz_eigen(n_terms: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues lambda_n and coefficients G_n, n = 0..n_terms-1."""
    n = np.arange(n_terms, dtype=float)
    lam = 4.0 * n + 8.0 / 3.0
    G = 1.01276 * lam ** (-1.0 / 3.0)
    k = min(n_terms, len(_LAMBDA))
    lam[:k] = _LAMBDA[:k]
    G[:k] = _G[:k]
    return lam, G


def theta_m(x_star, n_terms: int = 400):
    """Mixing-cup concentration deficit (c_w - c_m)/c_w at Graetz coordinate x* > 0."""
    x = np.asarray(x_star, dtype=float)
    if np.any(x <= 0):
        raise ValueError("theta_m needs x* > 0")
    lam, G = graetz_eigen(n_terms)
    terms = (G / lam**2)[None, :] * np.exp(-2.0 * lam[None, :] ** 2 * x.reshape(-1, 1))
    out = 8.0 * terms.sum(axis=1)
    return out.reshape(x.shape) if x.shape else float(out[0])


def x_star(D: float, length: float, B: float, Q: float) -> float:
    """Graetz coordinate x* = pi D x / (4 B Q) at distance ``length`` from the entrance."""
    return math.pi * D * length / (4.0 * B * Q)


def graetz_uptake(B: float, Q: float, c_w: float, D: float, length: float) -> float:
    """N_flow = B Q c_w (1 - theta_m) of a wall length ``length`` held at c_w."""
    return B * Q * c_w * (1.0 - theta_m(x_star(D, length, B, Q)))


def mean_nusselt(x: float) -> float:
    """Mean Nusselt number Nu_m = -ln(theta_m) / (4 x*) (for the reference table)."""
    return -math.log(theta_m(x)) / (4.0 * x)


def regression_eq15(dP: float, R: float, L: float, c_mat: float, B: float, D: float) -> float:
    """Regression Eq (15): N_flow ~ K1 K2 dP / (K2 + K1 dP^(2/3)),
    K1 = c_mat B / R (Eq 13), K2 = alpha c_mat (D^2 B L^2 / R)^(1/3) (Eq 12)."""
    K1 = c_mat * B / R
    K2 = ALPHA * c_mat * (D**2 * B * L**2 / R) ** (1.0 / 3.0)
    return K1 * K2 * dP / (K2 + K1 * dP ** (2.0 / 3.0))


def poiseuille_dP(u_centre: float, R0: float, L: float, mu: float) -> float:
    """Pressure drop giving centreline speed u_c in a straight tube: u_c = dP R0^2 / (4 mu L)."""
    return 4.0 * mu * L * u_centre / R0**2


def poiseuille_Q(dP: float, R0: float, L: float, mu: float) -> float:
    """Poiseuille flow rate pi dP R0^4 / (8 mu L) (Eq 11)."""
    return math.pi * dP * R0**4 / (8.0 * mu * L)
