"""PETSc solver helpers shared by every solve: converged-reason checks and
KSP monitors.  Option sets for the Stokes and transport solvers live next to
their problems but go through :func:`check_converged` here.
"""

from __future__ import annotations

from petsc4py import PETSc

from capillary.log import get_logger, verbose

_log = get_logger("solvers")


class SolverError(RuntimeError):
    """A PETSc solve that did not converge: names the reason and iterations."""

    def __init__(self, what: str, reason: str, iterations: int, residual: float | None = None):
        self.what, self.reason, self.iterations, self.residual = what, reason, iterations, residual
        res = "" if residual is None else f", residual norm {residual:.3e}"
        super().__init__(f"{what}: PETSc solver did not converge: {reason} after {iterations} iterations{res}")


def _reason_names(enum) -> dict[int, str]:
    return {getattr(enum, n): n for n in dir(enum) if not n.startswith("_") and isinstance(getattr(enum, n), int)}


_KSP_REASONS = _reason_names(PETSc.KSP.ConvergedReason)
_SNES_REASONS = _reason_names(PETSc.SNES.ConvergedReason)


def ksp_reason_name(reason: int) -> str:
    """PETSc's name of a KSPConvergedReason (e.g. ``DIVERGED_ITS``)."""
    return _KSP_REASONS.get(int(reason), f"UNKNOWN({int(reason)})")


def check_converged(ksp: PETSc.KSP, what: str) -> int:
    """Raise :class:`SolverError` unless ``ksp`` converged; return its iterations.

    A direct solve (``preonly``) reports ``CONVERGED_ITS``; a factorisation
    failure surfaces as ``DIVERGED_PC_FAILED`` with the PC's reason.
    """
    reason = ksp.getConvergedReason()
    its = ksp.getIterationNumber()
    if reason <= 0:
        name = ksp_reason_name(reason)
        if reason == getattr(PETSc.KSP.ConvergedReason, "DIVERGED_PC_FAILED", PETSc.KSP.ConvergedReason.DIVERGED_PCSETUP_FAILED):
            try:
                name += f" (PC: {ksp.getPC().getFailedReason()})"
            except Exception:  # pragma: no cover - older petsc4py
                pass
        raise SolverError(what, name, its, ksp.getResidualNorm())
    _log.debug("%s: %s in %d iterations (residual %.3e)", what, ksp_reason_name(reason), its, ksp.getResidualNorm())
    return its


def check_snes_converged(snes: PETSc.SNES, what: str) -> int:
    """Raise :class:`SolverError` unless the Newton solve converged."""
    reason = snes.getConvergedReason()
    its = snes.getIterationNumber()
    if reason <= 0:
        raise SolverError(what, _SNES_REASONS.get(int(reason), str(reason)), its, snes.getFunctionNorm())
    return its


def attach_monitor(ksp: PETSc.KSP, what: str) -> None:
    """With ``-v``, log every Krylov iteration's residual norm (rank 0)."""
    if not verbose():
        return
    log = get_logger("solvers.monitor")

    def _monitor(_ksp, it, rnorm):
        log.debug("%s  KSP it %4d  |r| = %.6e", what, it, rnorm)

    ksp.setMonitor(_monitor)
