"""O2 transport (Eq 6, 7d): N_max against the exact annulus law, N_flow
against the Graetz series, exact linearity in c_mat, the sweep's reuse of one
Stokes solve, the Newton path (a linear 'curve' must reproduce the linear
solve), solver agreement, checkpoints, and rank independence.

Meshes are coarse (tests/o2_meshes.py); the refinement studies that reach the
issue's 0.5 % / 1 % targets are in benchmarks/bench_transport.py.  The
tolerances below are the coarse meshes' measured errors rounded up.
"""

import math

import numpy as np
import pytest
from mpi4py import MPI

from capillary import hemoglobin as hb
from capillary import mesh as cmesh
from capillary import scaling as sc
from capillary import transport as tr
from capillary.config import FlowSettings, TransportSettings
from capillary.flow import flow_rates, solve_stokes, u_max
from capillary.geometry import tags
from capillary.params import PhysicalParams
from capillary.solvers import SolverError

from o2_meshes import MESHES, load

#: the Stokes solve is not under test here: MUMPS is the fastest on these small meshes
STOKES = FlowSettings(solver="mumps")

P = PhysicalParams()
C = P.c_mat_ug_um3


@pytest.fixture(scope="module")
def straight(comm, shared_tmp):
    vm = load(comm, shared_tmp, "straight")
    lumen = cmesh.extract(vm, tags.LUMEN)
    sol = solve_stokes(lumen, 1.0, P.mu, STOKES)
    return vm, lumen, sol


def _R0(name):
    return MESHES[name][1]["radius"]


def test_velocity_on_parent_exact(straight):
    vm, lumen, sol = straight
    w = tr.velocity_on_parent(vm, lumen, sol.u)
    import ufl
    from dolfinx import fem
    from capillary import fluxes as flx
    n = ufl.FacetNormal(vm.mesh)
    ds = vm.measure("ds")
    Q_parent = flx.boundary_integral(fem.form(ufl.dot(w, n) * ds(vm.outlet_ids())), vm.comm)
    Q_sub = flow_rates(sol)["OUTLET_1"]
    assert Q_parent == pytest.approx(Q_sub, rel=1e-12)
    assert tr.max_speed(w) == pytest.approx(u_max(sol), rel=1e-12)
    # zero in the tissue
    dx = vm.measure("dx")
    assert flx.boundary_integral(fem.form(ufl.dot(w, w) * dx(tags.TISSUE)), vm.comm) == 0.0


def test_n_max_annulus(comm, shared_tmp):
    """Diffusion-limited N_max against 2 pi D L c_mat / ln(1 + d/R0) (exact in 3D)."""
    vm = load(comm, shared_tmp, "annulus")
    prob = tr.diffusion_limited_problem(vm, P, TransportSettings())
    res = prob.solve()
    _, g, _ = MESHES["annulus"]
    exact = sc.n_max_annulus_exact(P.D, g["length"], C, g["radius"], g["thickness"])
    assert res.variant == "max" and res.N == 0.0
    assert abs(res.N_max / exact - 1) < 0.005, res.N_max / exact - 1  # measured: +0.024 %
    assert res.inflow["WALL"] == pytest.approx(-res.N_max, rel=1e-8)
    assert res.balance.error < 1e-8


def test_n_flow_graetz(comm, shared_tmp):
    """Flow-limited N_flow against the Graetz series at x* = 0.1, 0.05, 0.025
    (Pe_eff = 100, 200, 400: axial diffusion negligible)."""
    vm = load(comm, shared_tmp, "graetz")
    lumen = cmesh.extract(vm, tags.LUMEN)
    sol = solve_stokes(lumen, 1.0, P.mu, STOKES)
    prob = tr.flow_limited_problem(lumen, sol.u, sol.dP, P, TransportSettings())
    L, R0 = MESHES["graetz"][1]["length"], _R0("graetz")
    Q1 = prob.Q(1.0)
    targets = (0.1, 0.05, 0.025)
    pressures = [sc.graetz_x_star(P.D, L, P.B, Q1) / x for x in targets]
    points = tr.sweep([prob], pressures, R0, progress=False)
    errs = []
    for x, pt in zip(sorted(targets, reverse=True), points):
        res = pt.flow
        assert sc.graetz_x_star(P.D, L, P.B, res.Q) == pytest.approx(x, rel=1e-12)
        assert pt.pe_eff >= 100 * (1 - 1e-9)
        exact = sc.graetz_n_flow(P.D, L, P.B, res.Q, C)
        errs.append(res.N / exact - 1)
        assert res.balance.error < 1e-7
        assert res.inflow["INLET"] <= 0.0  # the small diffusive inlet loss
    assert max(abs(e) for e in errs) < 0.01, errs  # measured: -0.24 %, -0.32 %, -0.10 %


def test_linear_in_c_mat(straight):
    vm, lumen, sol = straight
    a = tr.full_problem(vm, lumen, sol.u, sol.dP, P, TransportSettings()).solve(2.0)
    P2 = PhysicalParams(c_mat=2 * P.c_mat)
    b = tr.full_problem(vm, lumen, sol.u, sol.dP, P2, TransportSettings()).solve(2.0)
    assert b.N / a.N == pytest.approx(2.0, rel=1e-8)
    assert b.inflow["VILLUS"] / a.inflow["VILLUS"] == pytest.approx(2.0, rel=1e-8)


def test_sweep_reuses_one_stokes_solve(straight):
    """Sweep on one problem == fresh problems built on sol.scaled(dP); the
    regimes' ordering N < N_flow, N < N_max; Pe_eff proportional to dP."""
    vm, lumen, sol = straight
    S = TransportSettings()
    full = tr.full_problem(vm, lumen, sol.u, sol.dP, P, S)
    flow = tr.flow_limited_problem(lumen, sol.u, sol.dP, P, S)
    nmax = tr.diffusion_limited_problem(vm, P, S).solve().N_max
    pressures = [0.5, 2.0, 8.0]
    pts = tr.sweep([full, flow], pressures, _R0("straight"), progress=False)
    Ns = [p.full.N for p in pts]
    assert all(np.diff(Ns) > 0)
    for p in pts:
        assert 0 < p.full.N < p.flow.N and p.full.N < nmax
        assert 0 < p.N_ratio < 1
        assert p.pe_eff == pytest.approx(pts[0].pe_eff * p.dP / pts[0].dP, rel=1e-12)
    fresh = tr.full_problem(vm, lumen, sol.scaled(8.0).u, 8.0, P, S).solve()
    assert fresh.N == pytest.approx(pts[-1].full.N, rel=1e-8)
    # the blood leaves more saturated the smaller dP: N_flow / (B Q c_mat) -> 1 (Eq 13), and
    # equals 1 - theta_m(x*) of the Graetz series (Pe_eff ~ 30 here: a few % of axial diffusion)
    sat = [p.flow.N / (P.B * p.flow.Q * C) for p in pts]
    assert all(np.diff(sat) < 0) and sat[0] < 1
    L = MESHES["straight"][1]["length"]
    assert sat[0] == pytest.approx(1 - sc.graetz_theta_m(sc.graetz_x_star(P.D, L, P.B, pts[0].flow.Q)), rel=0.05)
    assert all(p.full.pe_eff == p.pe_eff for p in pts)


def test_nonlinear_law(straight):
    """Newton (SNES) in conservative form: the linear curve S = K P reproduces
    the linear solve; the Hill curve converges, closes the balance and has a
    lumen-averaged enhancement between 1 and its maximum."""
    vm, lumen, sol = straight
    prob = tr.flow_limited_problem(lumen, sol.u, sol.dP, P, TransportSettings())
    lin = prob.solve(2.0)
    law_lin = hb.HaemoglobinLaw(curve=hb.LinearCurve())
    prob.c.x.array[:] = 0.5 * C  # Newton from a wrong start: one step for a linear law
    nl = prob.solve_nonlinear(2.0, law_lin, initial_guess=True)
    assert nl.N == pytest.approx(lin.N, rel=1e-7)
    assert nl.enhancement == pytest.approx(P.B, rel=1e-12)
    assert 1 <= nl.newton_iterations <= 2
    hill = hb.HaemoglobinLaw()
    res = prob.solve_nonlinear(2.0, hill)
    assert res.balance.error < 1e-6
    emax = float(hill.enhancement(np.linspace(1e-16, C, 2000)).max())
    assert 1.0 < res.enhancement < emax
    assert res.N == pytest.approx(lin.N, rel=0.3)  # Fig 3C vs 3D: close to the linear law
    assert 1 <= res.newton_iterations <= 20
    # post-processing: the fluxes of the converged c, recomputed without solving, are the solver's
    c = prob.c.x.array.copy()
    prob.solve(0.5)  # the problem's own state moves elsewhere first
    ev = prob.evaluate(c, 2.0, law=hill)
    assert ev.N == pytest.approx(res.N, rel=1e-12)
    assert ev.enhancement == pytest.approx(res.enhancement, rel=1e-12)
    for k, v in res.inflow.items():
        assert ev.inflow[k] == pytest.approx(v, rel=1e-10, abs=1e-12 * abs(res.N)), k
    assert ev.balance.error == pytest.approx(res.balance.error, rel=1e-6, abs=1e-14)


def test_mumps_matches_iterative(straight):
    vm, lumen, sol = straight
    it = tr.full_problem(vm, lumen, sol.u, sol.dP, P, TransportSettings()).solve(4.0)
    lu = tr.full_problem(vm, lumen, sol.u, sol.dP, P, TransportSettings(solver="mumps")).solve(4.0)
    assert lu.N == pytest.approx(it.N, rel=1e-8)
    assert it.iterations > 1 and lu.iterations == 1


def test_divergence_raises(straight):
    vm, lumen, sol = straight
    prob = tr.flow_limited_problem(lumen, sol.u, sol.dP, P, TransportSettings(ksp_max_it=2))
    with pytest.raises(SolverError, match=r"O2 transport \(flow.*DIVERGED_(MAX_IT|ITS) after 2 iterations"):
        prob.solve(1.0)


def test_bad_inputs(straight):
    vm, lumen, sol = straight
    prob = tr.diffusion_limited_problem(vm, P, TransportSettings())
    assert prob.solve().N_max > 0  # (a solve also consumes the problem's PETSc options)
    with pytest.raises(ValueError, match="nonlinear haemoglobin law applies"):
        prob.solve_nonlinear(1.0, hb.HaemoglobinLaw())
    with pytest.raises(ValueError, match="variant must be one of"):
        tr.TransportProblem("bogus", vm.mesh, vm.facet_tags, None, 1.0, P, TransportSettings(), [], None, (), ())
    with pytest.raises(ValueError, match="no results"):
        tr.write_fields("/nonexistent", [])


def test_write_fields_roundtrip(straight, shared_tmp, comm):
    import adios4dolfinx
    from dolfinx import fem
    vm, lumen, sol = straight
    prob = tr.full_problem(vm, lumen, sol.u, sol.dP, P, TransportSettings())
    results = [prob.solve(1.0), prob.solve(3.0)]
    out = tr.write_fields(shared_tmp / "o2_out", results, name="c_full")
    assert out["checkpoint"].exists() and out["vtx"].exists()
    assert not any(p.name.endswith(".part") for p in (shared_tmp / "o2_out").iterdir())
    # adios4dolfinx reads a function onto the mesh read from the same file (any number of ranks)
    import ufl
    msh = adios4dolfinx.read_mesh(out["checkpoint"], comm)
    assert cmesh.num_cells(msh) == cmesh.num_cells(vm.mesh)
    V = fem.functionspace(msh, ("Lagrange", TransportSettings().degree))
    for r in results:
        c = fem.Function(V)
        adios4dolfinx.read_function(out["checkpoint"], c, time=r.dP, name="c")
        for f in (lambda w: w * ufl.dx, lambda w: w * w * ufl.dx):
            a = comm.allreduce(fem.assemble_scalar(fem.form(f(c))), op=MPI.SUM)
            b = comm.allreduce(fem.assemble_scalar(fem.form(f(r.c))), op=MPI.SUM)
            assert a == pytest.approx(b, rel=1e-12)

@pytest.mark.mpi
def test_rank_independent(comm, shared_tmp):
    """N (full and flow) on 2 ranks equals N on 1 rank (each rank alone) to 1e-6."""
    def run(c):
        vm = load(comm, shared_tmp, "straight", load_comm=c)
        lumen = cmesh.extract(vm, tags.LUMEN)
        sol = solve_stokes(lumen, 1.0, P.mu, STOKES)
        S = TransportSettings()
        full = tr.full_problem(vm, lumen, sol.u, sol.dP, P, S).solve(5.0)
        flow = tr.flow_limited_problem(lumen, sol.u, sol.dP, P, S).solve(5.0)
        nmax = tr.diffusion_limited_problem(vm, P, S).solve().N_max
        return full.N, flow.N, nmax
    assert comm.size == 2
    two = run(comm)
    one = run(MPI.COMM_SELF)
    for a, b in zip(two, one):
        assert abs(a / b - 1) < 1e-6
