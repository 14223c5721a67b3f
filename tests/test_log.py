"""Rank-aware logging: rank 0 prints, other ranks only errors (prefixed)."""

import io
import logging

import pytest

from capillary.log import get_logger, setup_logging, verbose


def _capture(comm, verbosity, emit):
    buf = io.StringIO()
    setup_logging(verbosity, comm=comm, stream=buf)
    emit(get_logger("test"))
    logging.getLogger("capillary").handlers[0].flush()
    return buf.getvalue()


def test_levels(comm):
    from mpi4py import MPI

    self = MPI.COMM_SELF
    out = _capture(self, 0, lambda log: (log.debug("dbg"), log.info("inf")))
    assert "inf" in out and "dbg" not in out
    assert not verbose()
    out = _capture(self, 1, lambda log: log.debug("dbg"))
    assert "dbg" in out and verbose()
    out = _capture(self, -1, lambda log: (log.info("inf"), log.warning("warn")))
    assert "inf" not in out and "warn" in out
    setup_logging(0)


@pytest.mark.mpi
def test_only_rank0_prints_info_and_errors_carry_the_rank(comm):
    out = _capture(comm, 0, lambda log: (log.info("hello"), log.error("bad thing")))
    outs = comm.gather(out, root=0)
    setup_logging(0)
    if comm.rank == 0:
        assert "hello" in outs[0] and "bad thing" in outs[0]
        assert "hello" not in outs[1]
        assert "[rank 1] ERROR bad thing" in outs[1]
