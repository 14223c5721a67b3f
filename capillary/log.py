"""Rank-aware logging.

Rank 0 prints at the chosen level (INFO by default, DEBUG with ``-v``); the
other ranks print only errors, prefixed with their rank, so that an
``mpirun -n 2`` run reads like a serial one.  ``-v`` also makes
:mod:`capillary.solvers` attach PETSc KSP monitors, so convergence histories
appear in the log (as fenicsx-pulse and FESTIM users expect).
"""

from __future__ import annotations

import logging
import sys

from mpi4py import MPI

LOGGER_NAME = "capillary"


def get_logger(name: str | None = None) -> logging.Logger:
    """The package logger, or a child of it (``capillary.flow`` ...)."""
    return logging.getLogger(LOGGER_NAME if not name else f"{LOGGER_NAME}.{name.removeprefix('capillary.')}")


class _RankFilter(logging.Filter):
    def __init__(self, rank: int):
        super().__init__()
        self.rank = rank

    def filter(self, record: logging.LogRecord) -> bool:
        record.rank = self.rank
        return self.rank == 0 or record.levelno >= logging.ERROR


def setup_logging(verbosity: int = 0, comm: MPI.Comm = MPI.COMM_WORLD, stream=None) -> logging.Logger:
    """Configure the ``capillary`` logger for this rank.

    verbosity 0: INFO on rank 0; 1 (``-v``): DEBUG, with PETSc convergence
    monitors; -1 (``-q``): WARNING.
    """
    level = {-1: logging.WARNING, 0: logging.INFO}.get(verbosity, logging.DEBUG)
    logger = logging.getLogger(LOGGER_NAME)
    for h in list(logger.handlers):
        logger.removeHandler(h)
    handler = logging.StreamHandler(stream or sys.stderr)
    rank = comm.rank
    fmt = "%(message)s" if comm.size == 1 or rank == 0 else "[rank %(rank)d] %(levelname)s %(message)s"
    if verbosity > 0:
        fmt = "%(asctime)s %(name)s %(levelname)s: " + fmt
    handler.setFormatter(logging.Formatter(fmt, datefmt="%H:%M:%S"))
    handler.addFilter(_RankFilter(rank))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    return logger


def verbose() -> bool:
    """True when DEBUG output (``-v``) is on."""
    return logging.getLogger(LOGGER_NAME).isEnabledFor(logging.DEBUG)
