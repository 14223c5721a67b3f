"""Axisymmetric model (Eq 8): Poiseuille, Graetz, mesh map, O2 balance."""

import math

import numpy as np
import pytest
from mpi4py import MPI  # noqa: F401  (before dolfinx)

from capillary.dilation.model import AxisymmetricModel, MeshResolution
from capillary.dilation.shape import RADIUS_DEFINITIONS, ShapeFamily, radius
from capillary.scaling import graetz_n_flow, graetz_nusselt_mean as mean_nusselt, graetz_theta_m as theta_m
from capillary.params import PhysicalParams

RAV = RADIUS_DEFINITIONS["rav"]
RMIN = RADIUS_DEFINITIONS["rmin"]
COARSE = MeshResolution(nr=6, hz_d=1.6, hz_edge=0.3, hz_u=6.0)


@pytest.fixture(scope="module")
def model():
    return AxisymmetricModel(RAV, ShapeFamily(2, True))


def test_graetz_series_reference_table():
    # verification.md section 2 (converged series, 5 digits)
    table = [(0.001, 0.94032, 15.384), (0.005, 0.83622, 8.943), (0.01, 0.75111, 7.155),
             (0.02, 0.62803, 5.815), (0.05, 0.39530, 4.641), (0.1, 0.18971, 4.156), (0.2, 0.04393, 3.906)]
    for x, th, nu in table:
        assert abs(theta_m(x) - th) < 2e-5
        assert abs(mean_nusselt(x) - nu) < 2e-3


def test_dP_gives_centreline_speed(model):
    ph = PhysicalParams()
    assert math.isclose(model.dP * RAV.R0**2 / (4 * ph.mu * RAV.L), 300.0, rel_tol=1e-14)


def test_straight_tube_poiseuille(model):
    """Taylor-Hood P2 holds the parabola exactly: Q = pi dP R0^4 / (8 mu L) to round-off."""
    r = model.solve([0.0, 0.0])
    Q = math.pi * model.dP * RAV.R0**4 / (8 * 1e-3 * RAV.L)
    assert abs(r.Q / Q - 1) < 1e-10
    u = model.uh.x.array.reshape(-1, 2)
    assert abs(np.max(u[:, 1]) / 300.0 - 1) < 1e-10


def test_straight_tube_graetz_uptake(model):
    """Advective outflow N vs B Q c_w (1 - theta_m(x*)), heated length lambda, at Pe_eff = 468 (>= 100).
    The model keeps axial diffusion, which adds ~0.7 % on converged meshes; the claim is 1 %."""
    ph = PhysicalParams()
    assert model.pe_eff()["u0_dP_R0^2/(mu_L)"] > 100
    r = model.solve([0.0, 0.0])
    Ng = graetz_n_flow(ph.D, RAV.lam, ph.B, r.Q, ph.c_mat_ug_um3)
    assert abs(r.N / Ng - 1) < 0.01
    # c = 0 far upstream: the inlet loss is negligible, and the balance is exact for a straight tube
    assert abs(r.N_inlet) < 1e-8 * r.N
    assert abs(r.balance) < 1e-10


def test_mesh_map_preserves_wall_and_axis(model):
    p = [0.9, -0.3]
    model.set_shape(p)
    wp = model.wall_points()
    assert len(wp) > 50
    assert np.allclose(wp[:, 1], radius(wp[:, 0], RAV, model.family, p), rtol=0, atol=1e-12)
    x = model.mesh.geometry.x
    assert np.allclose(x[np.isclose(model.rhat, 0.0), 0], 0.0)
    # the mapped mesh's volume 2 pi int r dA equals the exact volume of the revolved polygonal
    # wall (a sum of conical frustums through the wall vertices), and both are within the
    # O(h^2) chord error of pi int R(z)^2 dz
    import dolfinx.fem as fem
    import ufl
    X = ufl.SpatialCoordinate(model.mesh)
    vol = fem.assemble_scalar(fem.form(2 * math.pi * X[0] * ufl.dx(domain=model.mesh)))
    zw, rw = wp[np.argsort(wp[:, 0])].T
    frustums = math.pi / 3 * np.sum(np.diff(zw) * (rw[:-1] ** 2 + rw[:-1] * rw[1:] + rw[1:] ** 2))
    assert abs(vol / frustums - 1) < 1e-12
    z = np.linspace(0, RAV.L, 20001)
    smooth = math.pi * np.trapezoid(radius(z, RAV, model.family, p) ** 2, z)
    assert 0 < 1 - vol / smooth < 1e-3  # chords lie inside a convex-ish bulge


def test_dilated_shape_balance_and_variants(model):
    r = model.solve([1.0, 0.0])
    base = model.solve([0.0, 0.0])
    assert r.Q > base.Q                        # a dilation lowers the resistance
    assert abs(r.balance) < 1e-4               # residual flux in = advective flux out
    s3 = AxisymmetricModel(RAV, ShapeFamily(2, True), variant="s3")
    r3 = s3.solve([1.0, 0.0])
    assert r3.N > r.N                          # more wall at c_mat -> more uptake (maximum principle)
    assert abs(r3.Q / r.Q - 1) < 1e-12         # same flow
    assert r3.N_inlet < 0                      # c = c_mat next to the inlet: a diffusive loss there


def test_uptake_scales_with_c_mat():
    m1 = AxisymmetricModel(RAV, res=MeshResolution(nr=6, hz_d=2.0, hz_edge=0.5, hz_u=6.0))
    m2 = AxisymmetricModel(RAV, physics=PhysicalParams(c_mat=0.14),
                           res=MeshResolution(nr=6, hz_d=2.0, hz_edge=0.5, hz_u=6.0))
    assert math.isclose(m2.solve([0.5]).N, 2 * m1.solve([0.5]).N, rel_tol=1e-12)


def test_straight_tube_graetz_rmin():
    """The other radius definition (R0 = 2.8, lambda = 23, Pe_eff = 279) on a coarse mesh."""
    ph = PhysicalParams()
    m = AxisymmetricModel(RMIN, res=COARSE)
    r = m.solve([0.0])
    Ng = graetz_n_flow(ph.D, RMIN.lam, ph.B, r.Q, ph.c_mat_ug_um3)
    assert abs(r.N / Ng - 1) < 0.01


def test_mirror_image_has_same_flow_rate():
    """Stokes reversibility: the mirror image z -> L - z of an asymmetric dilation (antisymmetric
    mode C3 flipped) has the same resistance."""
    m = AxisymmetricModel(RAV, ShapeFamily(4, False), res=COARSE)
    assert m.family.modes == ("C2", "C3", "S3", "C4")
    p = np.array([1.0, 0.3, -0.2, 0.1])
    mirror = p * np.array([1.0, -1.0, 1.0, 1.0])
    r1, r2 = m.solve(p), m.solve(mirror)
    assert abs(r1.Q / r2.Q - 1) < 1e-4
    assert abs(r1.balance) < 1e-3 and abs(r2.balance) < 1e-3


def test_s3_robin_limits():
    """S3 variant: the Robin conductance h = D/(R0 ln(1 + d/R0)) on gamma_u; d -> 0 tends to
    c = c_mat on the whole wall, and N falls monotonically with d towards the Eq 8 value."""
    p = [1.0]
    n = {}
    for d in (0.0, 1e-6, 10.0, 51.0):
        n[d] = AxisymmetricModel(RAV, variant="s3", villous_thickness=d, res=COARSE).solve(p)
    n8 = AxisymmetricModel(RAV, res=COARSE).solve(p)
    assert abs(n[1e-6].N / n[0.0].N - 1) < 1e-3
    assert n[0.0].N > n[10.0].N > n[51.0].N > n8.N
    r = n[51.0]
    assert r.N_undilated > 0 and abs(r.balance) < 1e-3


def _mms_error(n):
    """Manufactured axisymmetric Stokes flow with swirl-free u_r != 0 (so the hoop term and the
    cylindrical divergence matter): stream function psi = r^2 sin z gives
    u_r = -r cos z, u_z = 2 sin z (div_c u = 0), p = 0, body force f_r = -mu r cos z,
    f_z = 2 mu sin z (from -mu (lap u_r - u_r/r^2), -mu lap u_z).  Dirichlet on r = 1 and
    z = 0, u_r = 0 on the axis, traction on z = 1."""
    import dolfinx.fem.petsc
    import ufl
    from basix.ufl import element, mixed_element
    from dolfinx import fem, mesh as dmesh

    from capillary.dilation.model import stokes_axisym

    msh = dmesh.create_unit_square(MPI.COMM_SELF, n, n)
    P2 = element("Lagrange", msh.basix_cell(), 2, shape=(2,))
    P1 = element("Lagrange", msh.basix_cell(), 1)
    W = fem.functionspace(msh, mixed_element([P2, P1]))
    (u, p), (v, q) = ufl.TrialFunctions(W), ufl.TestFunctions(W)
    X = ufl.SpatialCoordinate(msh)
    r, z = X[0], X[1]
    mu = 1.3
    u_ex = ufl.as_vector([-r * ufl.cos(z), 2 * ufl.sin(z)])
    f = ufl.as_vector([-mu * r * ufl.cos(z), 2 * mu * ufl.sin(z)])
    # traction sigma.n on z = 1 (n = e_z): (mu (d_z u_r + d_r u_z), -p + 2 mu d_z u_z)
    t = ufl.as_vector([mu * r * ufl.sin(z), 2 * mu * 2 * ufl.cos(z)])
    fdim = 1
    top = dmesh.locate_entities_boundary(msh, fdim, lambda x: np.isclose(x[1], 1.0))
    ft = dmesh.meshtags(msh, fdim, np.sort(top).astype(np.int32), np.full(len(top), 1, np.int32))
    ds = ufl.Measure("ds", domain=msh, subdomain_data=ft)
    a = stokes_axisym(u, p, v, q, r, mu) * ufl.dx
    L = ufl.dot(f, v) * r * ufl.dx + ufl.dot(t, v) * r * ds(1)
    V, _ = W.sub(0).collapse()
    g = fem.Function(V)
    g.interpolate(lambda x: np.vstack([-x[0] * np.cos(x[1]), 2 * np.sin(x[1])]))
    dir_f = dmesh.locate_entities_boundary(msh, fdim, lambda x: np.isclose(x[0], 1.0) | np.isclose(x[1], 0.0))
    axis = dmesh.locate_entities_boundary(msh, fdim, lambda x: np.isclose(x[0], 0.0))
    bcs = [fem.dirichletbc(g, fem.locate_dofs_topological((W.sub(0), V), fdim, dir_f), W.sub(0)),
           fem.dirichletbc(0.0, fem.locate_dofs_topological(W.sub(0).sub(0), fdim, axis), W.sub(0).sub(0))]
    prob = dolfinx.fem.petsc.LinearProblem(a, L, bcs=bcs, petsc_options_prefix="test_mms_",
                                           petsc_options={"ksp_type": "preonly", "pc_type": "lu",
                                                          "pc_factor_mat_solver_type": "mumps"})
    wh = prob.solve()
    uh = wh.sub(0)
    err = fem.assemble_scalar(fem.form(ufl.dot(uh - u_ex, uh - u_ex) * r * ufl.dx))
    nrm = fem.assemble_scalar(fem.form(ufl.dot(u_ex, u_ex) * r * ufl.dx))
    return math.sqrt(err / nrm)


def test_axisymmetric_stokes_manufactured_solution():
    """The model's weak form (hoop term, cylindrical divergence, r weight) converges at the
    Taylor-Hood rate h^3 to a flow with u_r != 0; dropping the hoop term would not converge."""
    e1, e2 = _mms_error(4), _mms_error(8)
    assert e2 < 1e-4
    assert math.log2(e1 / e2) > 2.7
