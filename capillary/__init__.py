"""capillary: image-based modelling of blood flow and oxygen transfer in
feto-placental capillaries (Pearce et al. 2016, PLoS ONE 11(10): e0165369),
with FEniCSx/DOLFINx, PETSc and MPI."""

__version__ = "0.1.0"
