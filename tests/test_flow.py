"""Stokes (Eq 1, 7) on the straight villus against Poiseuille, and the exact
properties of the discrete problem (linearity, inlet/outlet reversibility,
k^3 scaling, mass balance of the branched villus, rank independence, solver
agreement, converged-reason checks).

The mesh is coarse (wall size 1.5 um capped at 2 pi R0 / 30 ~ 1.05 um by the
curvature sizing, R0 = 5 um) and short (L = 30 um: the exact Poiseuille
solution does not depend on L): the polygonal cross-section of N ~ 30 facets
has a relative area deficit of about (2 pi / N)^2 / 6 ~ 0.7 %, i.e. R
(~ A^-2) about 1.5 % too high, u_max (~ R0^2) and the WSS (~ R0) about 0.7 %
and 0.4 % low.  The tolerances below are those a priori bounds rounded up
(3 %, 2 %, 2 %); the refinement study down to < 0.5 % is
``benchmarks/bench_flow.py poiseuille``.
"""

import math

import numpy as np
import pytest
from mpi4py import MPI

from capillary import flow
from capillary import mesh as cmesh
from capillary.config import ConfigError, FlowSettings, parse_config
from capillary.geometry import tags, villi
from capillary.solvers import SolverError

MU = 1.0e-3      # Pa s
DP = 1.0         # Pa
R0, L = 5.0, 30.0
SIZE = dict(size=4.0, wall_size=1.5, wall_distance=6.0)


def _msh(comm, path, kind="straight", **kw):
    if comm.rank == 0 and not path.exists():
        params = villi.StraightParams(radius=R0, length=L) if kind == "straight" else None
        villi.generate_msh(kind, path, params=params, **{**SIZE, **kw})
    comm.barrier()
    return path


@pytest.fixture(scope="module")
def lumen(comm, shared_tmp):
    vm = cmesh.load_msh(_msh(comm, shared_tmp / "flow_straight.msh"), comm)
    return cmesh.extract(vm, tags.LUMEN)


@pytest.fixture(scope="module")
def sol(lumen):
    return flow.solve_stokes(lumen, DP, MU, FlowSettings())


def test_poiseuille_resistance(sol):
    R = flow.resistance(sol)
    R_exact = flow.poiseuille_resistance(MU, L, R0)
    assert R == pytest.approx(R_exact, rel=0.03)
    assert R > R_exact  # the faceted tube is narrower than the circle


def test_poiseuille_u_max(sol):
    assert flow.u_max(sol) == pytest.approx(flow.poiseuille_u_max(DP, MU, L, R0), rel=0.02)


def test_wall_shear_stress_poiseuille(sol):
    # exact: tau_w = dP R0 / (2 L) uniformly on the wall
    field, stats = flow.wall_shear_stress(sol)
    exact = DP * R0 / (2 * L)
    assert stats["mean"] == pytest.approx(exact, rel=0.02)
    assert stats["p5"] <= stats["p50"] <= stats["p95"]
    assert stats["p50"] == pytest.approx(exact, rel=0.02)
    assert stats["area"] == pytest.approx(2 * math.pi * R0 * L, rel=0.02)
    n = field.function_space.dofmap.index_map.size_local
    assert field.x.array[:n].min() >= 0.0


def test_flow_balance(sol):
    q = flow.flow_rates(sol)
    assert set(q) == {"INLET", "OUTLET_1"}
    assert q["INLET"] < 0
    Q = flow.inflow(sol)
    outlets = sum(v for k, v in q.items() if k.startswith("OUTLET"))
    assert abs(outlets - Q) / Q < 1e-6


def test_linearity_scaling(lumen, sol):
    """Stokes is linear: the solve at 2.5 dP equals sol.scaled(2.5 dP)."""
    direct = flow.solve_stokes(lumen, 2.5 * DP, MU, FlowSettings(ksp_rtol=1e-10))
    scaled = sol.scaled(2.5 * DP)
    n = direct.u.function_space.dofmap.index_map.size_local * 3
    comm = lumen.mesh.comm
    diff = comm.allreduce(float(np.sum((direct.u.x.array[:n] - scaled.u.x.array[:n]) ** 2)), op=MPI.SUM)
    ref = comm.allreduce(float(np.sum(direct.u.x.array[:n] ** 2)), op=MPI.SUM)
    assert math.sqrt(diff / ref) < 1e-6
    assert flow.resistance(scaled) == pytest.approx(flow.resistance(sol), rel=1e-12)
    assert flow.resistance(direct) == pytest.approx(flow.resistance(sol), rel=1e-6)
    assert flow.inflow(scaled) == pytest.approx(2.5 * flow.inflow(sol), rel=1e-12)
    with pytest.raises(ValueError, match="dP"):
        sol.scaled(-1.0)


def test_inlet_outlet_swap(lumen, sol):
    """Reversibility: driving from OUTLET_1 gives the same |Q| (paper: < 0.01 %)."""
    swapped = flow.solve_stokes(lumen, DP, MU, FlowSettings(), inlet=tags.outlet_id(1))
    q = flow.flow_rates(swapped)
    assert q["INLET"] > 0 and q["OUTLET_1"] < 0
    assert abs(flow.inflow(swapped) / flow.inflow(sol) - 1) < 1e-4


def test_uniform_expansion_k3(comm, shared_tmp, sol):
    """A uniform 10 % expansion at fixed dP: Q x 1.1^3 = +33.1 % (exact for the discrete problem too)."""
    vm = cmesh.load_msh(_msh(comm, shared_tmp / "flow_straight.msh"), comm)
    vm.mesh.geometry.x[:] *= 1.1
    big = flow.solve_stokes(cmesh.extract(vm, tags.LUMEN), DP, MU, FlowSettings())
    assert flow.inflow(big) / flow.inflow(sol) == pytest.approx(1.331, rel=1e-6)


@pytest.fixture(scope="module")
def branched(comm, shared_tmp):
    vm = cmesh.load_msh(_msh(comm, shared_tmp / "flow_branched.msh", kind="branched", size=5.0,
                             wall_size=2.0, curvature=12), comm)
    return cmesh.extract(vm, tags.LUMEN)


def test_branched_balance(branched):
    """The two outlet flows of the branched villus sum to the inlet flow to solver tolerance."""
    sol = flow.solve_stokes(branched, DP, MU, FlowSettings(ksp_rtol=1e-10))
    q = flow.flow_rates(sol)
    assert set(q) == {"INLET", "OUTLET_1", "OUTLET_2"}
    Q = flow.inflow(sol)
    assert Q > 0 and q["OUTLET_1"] > 0 and q["OUTLET_2"] > 0
    assert abs(q["OUTLET_1"] + q["OUTLET_2"] - Q) / Q < 1e-8
    # the default villus is mirror-symmetric: equal daughters up to the (unsymmetric) mesh
    assert q["OUTLET_1"] / q["OUTLET_2"] == pytest.approx(1.0, rel=0.02)
    assert sol.info["unused_options"] == []  # every default PETSc option is recognised


def test_triangular_preconditioner(branched):
    """Block upper-triangular (Schur) preconditioner + FGMRES gives the same R as MUMPS."""
    direct = flow.solve_stokes(branched, DP, MU, FlowSettings(solver="mumps"))
    tri = flow.solve_stokes(branched, DP, MU, FlowSettings(ksp_type="fgmres", preconditioner="triangular"))
    assert tri.info["sub_pc"] == {"u": "gamg", "p": "ksp"}
    assert tri.info["true_residual"] < 1e-7
    assert flow.resistance(tri) == pytest.approx(flow.resistance(direct), rel=1e-6)
    with pytest.raises(ValueError, match="MINRES"):
        FlowSettings(ksp_type="minres", preconditioner="triangular")


def test_fieldsplit_matches_mumps(lumen, sol):
    direct = flow.solve_stokes(lumen, DP, MU, FlowSettings(solver="mumps"))
    assert direct.ksp_reason == "CONVERGED_ITS"
    assert flow.resistance(direct) == pytest.approx(flow.resistance(sol), rel=1e-6)
    assert flow.u_max(direct) == pytest.approx(flow.u_max(sol), rel=1e-5)
    assert sol.info["sub_pc"] == {"u": "gamg", "p": "jacobi"}
    assert direct.info["sub_pc"] == {"pc": "lu", "factor": "mumps"}
    # AMG built on the vector Laplacian instead of the strain operator: same discrete solution
    lap = flow.solve_stokes(lumen, DP, MU, FlowSettings(velocity_operator="laplacian"))
    assert flow.resistance(lap) == pytest.approx(flow.resistance(direct), rel=1e-6)


def test_velocity_sweeps_stronger_smoother(branched):
    """Two SSOR sweeps per AMG level: a stronger velocity block (fewer MINRES
    iterations), the same discrete solution; the setting reaches PETSc."""
    one = flow.solve_stokes(branched, DP, MU, FlowSettings())
    two = flow.solve_stokes(branched, DP, MU, FlowSettings(velocity_sweeps=2))
    assert two.iterations < one.iterations
    assert flow.resistance(two) == pytest.approx(flow.resistance(one), rel=1e-6)
    assert two.info["unused_options"] == []
    with pytest.raises(ConfigError, match="velocity_sweeps"):
        parse_config("[flow]\nvelocity_sweeps = 0\n")
    assert parse_config("[flow]\nvelocity_sweeps = 2\n").flow.velocity_sweeps == 2


def test_non_convergence_raises(lumen):
    # PETSc >= 3.24 calls KSP_DIVERGED_ITS "DIVERGED_MAX_IT"
    with pytest.raises(SolverError, match="DIVERGED_(MAX_IT|ITS) after 2 iterations") as err:
        flow.solve_stokes(lumen, DP, MU, FlowSettings(ksp_max_it=2))
    assert err.value.iterations == 2


def test_bad_inputs(lumen):
    with pytest.raises(ValueError, match="inlet tag"):
        flow.solve_stokes(lumen, DP, MU, inlet=tags.WALL)
    with pytest.raises(ValueError, match="silently ignored"):
        flow.solve_stokes(lumen, DP, MU, FlowSettings(petsc_options={"fieldsplit_0_pc_type": "lu"}))
    with pytest.raises(ValueError, match="dP"):
        flow.solve_stokes(lumen, 0.0, MU)


def test_quantities(sol):
    fq = flow.quantities(sol, villus_volume=math.pi * (R0 + 10) ** 2 * L, length=L)
    assert fq.R == pytest.approx(flow.resistance(sol), rel=1e-12)
    assert fq.R_cap == pytest.approx(fq.R / fq.lumen_volume, rel=1e-12)
    assert fq.lumen_volume == pytest.approx(math.pi * R0**2 * L, rel=0.02)
    assert fq.R_vil == pytest.approx(fq.R / (math.pi * 15**2 * L), rel=1e-12)
    assert fq.L2_over_R == pytest.approx(L**2 / fq.R, rel=1e-12)
    assert abs(fq.balance) < 1e-6


@pytest.mark.mpi
def test_resistance_rank_independent(comm, shared_tmp):
    """R on 2 ranks equals R on 1 rank (each rank solves alone too) to 1e-6."""
    path = _msh(comm, shared_tmp / "flow_straight.msh")
    R2 = flow.resistance(flow.solve_stokes(cmesh.extract(cmesh.load_msh(path, comm), tags.LUMEN),
                                           DP, MU, FlowSettings(ksp_rtol=1e-10)))
    self_comm = MPI.COMM_SELF
    R1 = flow.resistance(flow.solve_stokes(cmesh.extract(cmesh.load_msh(path, self_comm), tags.LUMEN),
                                           DP, MU, FlowSettings(ksp_rtol=1e-10)))
    assert comm.size == 2
    print(f"\nR on 2 ranks / R on 1 rank - 1 = {R2 / R1 - 1:+.2e}")
    assert abs(R2 / R1 - 1) < 1e-6
