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
        if reason == PETSc.KSP.ConvergedReason.DIVERGED_PCSETUP_FAILED:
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


# ------------------------------------------------------------ option sets
#
# The Stokes block solver names its fieldsplit blocks after the fields
# ("u", "p"), so PETSc's sub-solver prefixes are ``fieldsplit_u_`` and
# ``fieldsplit_p_``.  Options spelt ``fieldsplit_0_``/``fieldsplit_1_`` would
# be silently ignored by PETSc: :func:`check_option_names` rejects them and
# :func:`check_pc_types` verifies after set-up that the sub-PCs really are
# what the options asked for.

#: velocity block: smoothed-aggregation AMG (block size 3, rigid-body
#: near-nullspace set by the caller) with Chebyshev/Jacobi smoothing.  Every
#: component is a fixed symmetric positive linear operator, as MINRES needs.
STOKES_VELOCITY_GAMG: dict[str, object] = {
    "ksp_type": "preonly",
    "pc_type": "gamg",
    "pc_gamg_type": "agg",
    "pc_gamg_agg_nsmooths": 1,
    "pc_gamg_threshold": 0.02,
    "pc_gamg_square_graph": 1,
    "pc_gamg_coarse_eq_limit": 1000,
    "pc_gamg_reuse_interpolation": 1,
    "mg_levels_ksp_type": "chebyshev",
    "mg_levels_ksp_max_it": 2,
    "mg_levels_pc_type": "jacobi",
    "mg_levels_ksp_chebyshev_esteig_noisy": 1,
    "mg_levels_ksp_chebyshev_esteig_steps": 20,
    "mg_coarse_ksp_type": "preonly",
    "mg_coarse_pc_type": "lu",
    "mg_coarse_pc_factor_mat_solver_type": "mumps",
}

#: pressure block: the viscosity-scaled pressure mass matrix (1/mu) M_p,
#: approximated by a few Chebyshev-Jacobi steps (a fixed SPD polynomial; the
#: mass matrix is spectrally equivalent to its diagonal).
STOKES_PRESSURE_MASS: dict[str, object] = {
    "ksp_type": "chebyshev",
    "ksp_max_it": 3,
    "ksp_chebyshev_esteig_steps": 20,
    "pc_type": "jacobi",
    "ksp_norm_type": "none",
    "ksp_convergence_test": "skip",
}


def stokes_fieldsplit_options(rtol: float, max_it: int, ksp_type: str = "minres") -> dict[str, object]:
    """MINRES + additive fieldsplit: GAMG on u, (1/mu) M_p on p.

    Keys are relative to the KSP's prefix.  With an inner Krylov solve that is
    not a fixed linear operator (e.g. ``fieldsplit_p_ksp_type = cg``) the outer
    ``ksp_type`` must be ``fgmres``.
    """
    opts: dict[str, object] = {
        "ksp_type": ksp_type,
        "ksp_rtol": rtol,
        "ksp_atol": 0.0,
        "ksp_max_it": max_it,
        "ksp_norm_type": "preconditioned" if ksp_type == "minres" else "unpreconditioned",
        "pc_type": "fieldsplit",
        "pc_fieldsplit_type": "additive",
    }
    opts.update({f"fieldsplit_u_{k}": v for k, v in STOKES_VELOCITY_GAMG.items()})
    opts.update({f"fieldsplit_p_{k}": v for k, v in STOKES_PRESSURE_MASS.items()})
    return opts


def mumps_options() -> dict[str, object]:
    """Direct LU factorisation with MUMPS (the paper's solver)."""
    return {
        "ksp_type": "preonly",
        "pc_type": "lu",
        "pc_factor_mat_solver_type": "mumps",
        "mat_mumps_icntl_14": 80,  # workspace relaxation (%)
        "ksp_error_if_not_converged": 0,
    }


def check_option_names(options: dict, splits: tuple[str, ...] = ("u", "p")) -> None:
    """Reject ``fieldsplit_<i>_`` options that PETSc would silently ignore."""
    for key in options:
        k = str(key).lstrip("-")
        if k.startswith("fieldsplit_"):
            name = k[len("fieldsplit_"):].split("_", 1)[0]
            if name not in splits:
                raise ValueError(f"PETSc option {key!r}: the Stokes blocks are named "
                                 f"{', '.join('fieldsplit_' + s + '_' for s in splits)}; "
                                 f"'fieldsplit_{name}_' options would be silently ignored")


def set_options(prefix: str, options: dict) -> None:
    """Put ``options`` (keys without ``-`` and prefix) into PETSc's database."""
    db = PETSc.Options()
    for k, v in options.items():
        k = str(k).lstrip("-")
        if isinstance(v, bool):
            v = "true" if v else "false"
        db.setValue(f"{prefix}{k}", v)


def clear_options(prefix: str, options: dict) -> None:
    db = PETSc.Options()
    for k in options:
        name = f"{prefix}{str(k).lstrip('-')}"
        if db.hasName(name):
            db.delValue(name)


def check_pc_types(ksp: PETSc.KSP, expected: dict[str, str], what: str) -> dict[str, str]:
    """After set-up, check each fieldsplit sub-PC type; returns {split: type}.

    ``expected`` maps split name -> PC type requested by the options.
    """
    pc = ksp.getPC()
    subs = pc.getFieldSplitSubKSP()
    found = {}
    for name, sub in zip(expected, subs):
        found[name] = sub.getPC().getType()
        if found[name] != expected[name]:
            raise SolverError(what, f"fieldsplit_{name}_ PC is {found[name]!r}, options asked for "
                              f"{expected[name]!r} (options not applied)", 0)
    return found
