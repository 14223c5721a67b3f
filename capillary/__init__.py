"""capillary: image-based modelling of blood flow and oxygen transfer in
feto-placental capillaries (Pearce et al. 2016, PLoS ONE 11(10): e0165369),
with FEniCSx/DOLFINx, PETSc and MPI."""

__version__ = "0.1.0"

try:  # the PyPI wheel stack: put mpi4py.MPI ahead of DOLFINx's compiled modules
    import dolfinx_solver  # noqa: F401
except ImportError:  # DOLFINx from Docker, conda or Spack: nothing to order
    pass
