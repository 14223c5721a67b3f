"""Synthetic villi built with Gmsh OpenCASCADE, in um.

The paper's confocal images are not available, so these generators make
look-alike terminal villi (a bulb of tissue holding fetal capillaries, cut by
a base plane normal to z).  Each generator builds a lumen volume and a tissue
volume sharing the capillary wall; :func:`capillary.geometry.model.tag_model`
then assigns the physical groups of :mod:`capillary.geometry.tags`.

Generators
----------
``straight``
    A straight tube of radius R0 on the axis of a cylindrical villus of radius
    R0 + d and length L; inlet on z = 0, outlet on z = L, CUT on both end
    planes.  The verification geometry: Poiseuille (R = 8 mu L / (pi R0^4)),
    Graetz (N_flow) and the concentric annulus (N_max = 2 pi D L c_mat /
    ln(1 + d/R0), exact in 3D with zero flux on the end planes).

Each generator returns :class:`BuiltVillus` with the exact volumes and areas
of the ideal (curved) geometry, for verification of morphometry.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import gmsh

from capillary.geometry import model as gm


@dataclass(frozen=True)
class GeneratorParams:
    """Base of every generator's parameters (lengths in um)."""


def _pos(obj, *names):
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{n} must be a finite number > 0 (um), got {v!r}")


@dataclass(frozen=True)
class StraightParams(GeneratorParams):
    """Straight capillary on the axis of a cylindrical villus."""

    radius: float = field(default=5.0, metadata={"help": "capillary radius R0", "unit": "um", "check": "positive"})
    thickness: float = field(default=10.0, metadata={"help": "villous thickness d (villus radius R0 + d)",
                                                      "unit": "um", "check": "positive"})
    length: float = field(default=100.0, metadata={"help": "length L between the two cut planes",
                                                   "unit": "um", "check": "positive"})

    def __post_init__(self):
        _pos(self, "radius", "thickness", "length")


@dataclass(frozen=True)
class BuiltVillus:
    """What a generator built: Gmsh volume tags, planes, inlet, exact values."""

    lumen: list[int]
    tissue: list[int]
    z_planes: tuple[float, ...]
    inlet_point: tuple[float, float, float]
    exact: dict[str, float]  #: exact volumes/areas/lengths of the ideal geometry (um^3, um^2, um)


def build_straight(p: StraightParams, seed: int = 0) -> BuiltVillus:
    """``straight``: tube r < R0 inside villus r < R0 + d, 0 < z < L."""
    occ = gmsh.model.occ
    R0, Rv, L = p.radius, p.radius + p.thickness, p.length
    outer = occ.addCylinder(0, 0, 0, 0, 0, L, Rv)
    inner = occ.addCylinder(0, 0, 0, 0, 0, L, R0)
    out, out_map = occ.fragment([(3, outer)], [(3, inner)])
    occ.synchronize()
    lumen = [t for d, t in out_map[1] if d == 3]
    tissue = [t for d, t in out_map[0] if d == 3 and t not in lumen]
    exact = {
        "lumen_volume": math.pi * R0**2 * L,
        "villus_volume": math.pi * Rv**2 * L,
        "tissue_volume": math.pi * (Rv**2 - R0**2) * L,
        "wall_area": 2 * math.pi * R0 * L,
        "villus_area": 2 * math.pi * Rv * L,
        "inlet_area": math.pi * R0**2,
        "outlet_area": math.pi * R0**2,
        "cut_area": 2 * math.pi * (Rv**2 - R0**2),
        "capillary_length": L,
        "longest_path": L,
        "radius": R0,
        "villous_distance_mean": p.thickness,
    }
    return BuiltVillus(lumen, tissue, (0.0, L), (0.0, 0.0, 0.0), exact)


#: name -> (parameter class, builder)
GENERATORS: dict[str, tuple[type[GeneratorParams], Callable[..., BuiltVillus]]] = {
    "straight": (StraightParams, build_straight),
}


@contextlib.contextmanager
def gmsh_session(verbosity: int = 1):
    """Initialise Gmsh for the duration of a block (and finalise it after)."""
    started = not gmsh.isInitialized()
    if started:
        gmsh.initialize(interruptible=False)
    gmsh.option.setNumber("General.Terminal", 1 if verbosity > 1 else 0)
    gmsh.option.setNumber("General.Verbosity", 2 if verbosity <= 1 else 5)
    try:
        yield
    finally:
        if started:
            gmsh.finalize()


def build_model(kind: str, params: GeneratorParams | None = None, seed: int = 0) -> tuple[BuiltVillus, dict]:
    """Build and tag synthetic villus ``kind`` in the current Gmsh model."""
    if kind not in GENERATORS:
        raise gm.GeometryError(f"unknown generator {kind!r}; choose one of {', '.join(GENERATORS)}")
    pcls, builder = GENERATORS[kind]
    params = params or pcls()
    if not isinstance(params, pcls):
        raise TypeError(f"generator {kind!r} takes {pcls.__name__}, got {type(params).__name__}")
    gmsh.model.add(f"villus-{kind}")
    built = builder(params, seed)
    groups = gm.tag_model(built.lumen, built.tissue, built.z_planes, built.inlet_point)
    return built, groups


def generate_msh(kind: str, path: str | Path, params: GeneratorParams | None = None, seed: int = 0,
                 size: float = 4.0, wall_size: float = 1.5, wall_distance: float = 6.0,
                 order: int = 1, scale: float = 1.0) -> tuple[BuiltVillus, int]:
    """Build, mesh and save villus ``kind`` as a .msh; returns (built, n_tets).

    ``scale`` multiplies every length after meshing (a uniform expansion by
    k = scale: the exact test of Q ~ k^3 at fixed dP).
    """
    path = Path(path)
    with gmsh_session():
        built, groups = build_model(kind, params, seed)
        gm.set_mesh_size(size, wall_size, wall_distance, groups["WALL"])
        n = gm.generate(order=order)
        if scale != 1.0:
            if not (math.isfinite(scale) and scale > 0):
                raise gm.GeometryError(f"scale must be a finite number > 0, got {scale!r}")
            gmsh.model.mesh.affineTransform([scale, 0, 0, 0, 0, scale, 0, 0, 0, 0, scale, 0])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.msh")
        gm.write_msh(tmp)
        tmp.replace(path)
    return built, n
