"""Idealised axisymmetric capillary dilation and its shape optimisation
(Pearce et al. 2016, Eqs 8-10, Fig 4).

* :mod:`capillary.dilation.shape`    Eq (9)-(10) wall shapes, families, bounds
* :mod:`capillary.dilation.model`    axisymmetric Stokes + O2 forward model (Eq 8)
* :mod:`capillary.dilation.optimize` SLSQP multistart, sweeps, contour maps
"""
