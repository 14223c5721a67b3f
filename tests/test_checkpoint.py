"""Flow checkpoints: write u, p with the lumen submesh and its facet tags,
read back (also on another number of ranks) and recover the same Q and R;
VTX output for ParaView."""

import math

import numpy as np
import pytest
from mpi4py import MPI

from capillary import checkpoint, flow
from capillary import mesh as cmesh
from capillary.config import FlowSettings
from capillary.geometry import tags, villi

MU, DP = 1.0e-3, 2.0


def _lumen(comm, shared_tmp):
    path = shared_tmp / "ckpt_straight.msh"
    if comm.rank == 0 and not path.exists():
        villi.generate_msh("straight", path, params=villi.StraightParams(length=30.0), size=5.0, wall_size=2.0,
                           wall_distance=6.0)
    comm.barrier()
    return cmesh.extract(cmesh.load_msh(path, comm), tags.LUMEN)


@pytest.fixture(scope="module")
def sol(comm, shared_tmp):
    return flow.solve_stokes(_lumen(comm, shared_tmp), DP, MU, FlowSettings(solver="mumps"))


def _check_same(ck, sol):
    back = flow.StokesSolution.from_checkpoint(ck)
    assert ck.dP == sol.dP and ck.mu == sol.mu and ck.inlet == tags.INLET
    assert set(ck.openings) == {tags.INLET, tags.outlet_id(1)}
    q0, q1 = flow.flow_rates(sol), flow.flow_rates(back)
    assert q1.keys() == q0.keys()
    for k in q0:
        assert q1[k] == pytest.approx(q0[k], rel=1e-12)
    assert flow.u_max(back) == pytest.approx(flow.u_max(sol), rel=1e-12)
    # the facet tags came back: wall area and the WSS agree
    assert cmesh.area(ck.mesh, ck.facet_tags, tags.WALL) == pytest.approx(
        cmesh.area(sol.lumen.mesh, sol.lumen.facet_tags, tags.WALL), rel=1e-12)
    assert flow.wall_shear_stress(back)[1]["mean"] == pytest.approx(flow.wall_shear_stress(sol)[1]["mean"], rel=1e-10)
    # pressure: its integral over the lumen is unchanged
    import ufl
    from dolfinx import fem
    ip = [ck.mesh.comm.allreduce(fem.assemble_scalar(fem.form(s.p * ufl.dx)), op=MPI.SUM) for s in (back, sol)]
    assert ip[0] == pytest.approx(ip[1], rel=1e-12)


def test_round_trip(comm, shared_tmp, sol):
    path = shared_tmp / f"flow_rt_{comm.size}.bp"
    checkpoint.write_flow(path, sol)
    assert path.exists() and not (shared_tmp / f"flow_rt_{comm.size}.bp.part").exists()
    _check_same(checkpoint.read_flow(path, comm), sol)


def test_missing_file(comm, shared_tmp):
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        checkpoint.read_flow(shared_tmp / "nope.bp", comm)


def test_vtx(comm, shared_tmp, sol):
    wss, _ = flow.wall_shear_stress(sol)
    out = checkpoint.write_flow_vtx(shared_tmp / f"vtx_{comm.size}", sol, wss)
    assert [p.name for p in out] == ["u.bp", "p.bp", "wss.bp"]
    assert all(p.exists() for p in out)


@pytest.mark.mpi
def test_read_on_other_rank_count(comm, shared_tmp, sol):
    """Written on 2 ranks, read on 1 (each rank alone); written on 1, read on 2."""
    path2 = shared_tmp / "flow_n2.bp"
    checkpoint.write_flow(path2, sol)
    ck1 = checkpoint.read_flow(path2, MPI.COMM_SELF)
    q2 = flow.flow_rates(sol)
    q1 = flow.flow_rates(flow.StokesSolution.from_checkpoint(ck1))
    assert q1["INLET"] == pytest.approx(q2["INLET"], rel=1e-12)
    assert ck1.mesh.topology.index_map(3).size_local == cmesh.num_cells(sol.lumen.mesh)

    # write on one rank (rank 0, COMM_SELF), read on both
    path1 = shared_tmp / "flow_n1.bp"
    if comm.rank == 0:
        self_sol = flow.solve_stokes(_lumen_self(shared_tmp), DP, MU, FlowSettings(solver="mumps"))
        checkpoint.write_flow(path1, self_sol)
        q_self = flow.flow_rates(self_sol)["INLET"]
    else:
        q_self = None
    q_self = comm.bcast(q_self, root=0)
    ck2 = checkpoint.read_flow(path1, comm)
    assert flow.flow_rates(flow.StokesSolution.from_checkpoint(ck2))["INLET"] == pytest.approx(q_self, rel=1e-12)
    assert math.isclose(q_self, q2["INLET"], rel_tol=1e-6)


def _lumen_self(shared_tmp):
    return cmesh.extract(cmesh.load_msh(shared_tmp / "ckpt_straight.msh", MPI.COMM_SELF), tags.LUMEN)
