"""Morphometry (capillary.geometry.morphometry) against the generators' exact values.

For every generator, at the default mesh (size 4, wall_size 1,
wall_distance 6, curvature 30 elements per 2 pi): volumes and areas measured
on the mesh within 1 % of the exact CAD values, and the skeleton's total
length and longest inflow-to-outflow path within 3 % of the construction's
centreline (issue 3, Must show).  The exact values come from
``villi.exact_values`` (tests and benchmarks only); the morphometry sees
only the mesh.  The straight villus also has exact radius (R0) and villous
distance (d, s.d. 0).
"""

from __future__ import annotations

import json

import pytest

from capillary import mesh as cm
from capillary.cli import main
from capillary.geometry import morphometry, villi
from capillary.pipeline import on_root

#: morphometry field -> key of villi.exact_values
VOLUMES_AREAS = {
    "villus_volume": "villus_volume", "villus_area": "villus_area", "capillary_volume": "lumen_volume",
    "capillary_area": "wall_area", "tissue_volume": "tissue_volume", "inlet_area": "inlet_area",
    "cut_area": "cut_area",
}
LENGTHS = {"capillary_length": "capillary_length", "longest_path": "longest_path"}


@pytest.fixture(scope="module", params=list(villi.GENERATORS))
def measured(request, shared_tmp, comm):
    """(kind, morphometry of the default mesh, exact values)."""
    kind = request.param
    path = shared_tmp / f"default-{kind}.msh"
    on_root(comm, villi.generate_msh, kind, path)  # the default mesh
    m = morphometry.measure(cm.load_msh(path, comm))
    return kind, m, villi.exact_values(kind)


def _rel(m, exact, field, key):
    v = sum(m.outlet_areas) if field == "outlet_area" else getattr(m, field)
    return (v - exact[key]) / exact[key], v


def test_volumes_and_areas_within_1_percent(measured):
    kind, m, exact = measured
    rows = dict(VOLUMES_AREAS, outlet_area="outlet_area")
    rel = {}
    for f, k in rows.items():
        rel[f], v = _rel(m, exact, f, k)
        print(f"{kind:12s} {f:18s} exact {exact[k]:11.5g} mesh {v:11.5g} {100 * rel[f]:+.2f} %")
    assert max(abs(r) for r in rel.values()) <= 0.01, rel
    fv = exact["lumen_volume"] / exact["villus_volume"]
    fa = exact["wall_area"] / exact["villus_area"]
    assert abs(m.capillary_volume_fraction / fv - 1) <= 0.01
    assert abs(m.capillary_area_fraction / fa - 1) <= 0.01


def test_skeleton_lengths_within_3_percent(measured):
    kind, m, exact = measured
    for f, k in LENGTHS.items():
        r, v = _rel(m, exact, f, k)
        print(f"{kind:12s} {f:18s} exact {exact[k]:8.4g} skeleton {v:8.4g} {100 * r:+.2f} %")
        assert abs(r) <= 0.03, (f, v, exact[k])
    assert m.n_outlets == (2 if kind == "branched" else 1)


def test_radius_along_the_centreline(measured):
    """Constant-radius tubes: radius R0 (a polygon of 30 sides inscribes 0.55 % less);
    the dilated loop reaches R_max; the branched trunk R0 and branches branch_radius."""
    kind, m, exact = measured
    print(f"{kind}: radius {m.radius_mean:.3f} +- {m.radius_sd:.3f} in [{m.radius_min:.3f}, {m.radius_max:.3f}]")
    if kind in ("straight", "loop"):
        assert abs(m.radius_mean / exact["radius"] - 1) <= 0.01
        assert m.radius_sd <= 0.01 * exact["radius"]
    elif kind == "dilated-loop":
        assert abs(m.radius_max / exact["dilation_radius"] - 1) <= 0.03
        assert abs(m.radius_min / exact["radius"] - 1) <= 0.03
    else:
        assert exact["branch_radius"] * 0.97 <= m.radius_min
        assert m.radius_mean <= exact["radius"] * 1.03
    assert len(m.radius_profile) > 10
    assert m.radius_profile[-1][0] == pytest.approx(m.longest_path, rel=0.03)


def test_villous_distance(measured):
    """The straight villus: every capillary-surface point is d from the villous surface."""
    kind, m, exact = measured
    print(f"{kind}: villous distance {m.villous_distance_mean:.3f} +- {m.villous_distance_sd:.3f}")
    if kind == "straight":
        assert abs(m.villous_distance_mean / exact["villous_distance_mean"] - 1) <= 0.01
        assert m.villous_distance_sd <= 0.01 * exact["villous_distance_mean"]
    else:  # between the thinnest tissue and the villus radius
        assert exact["min_thickness"] * 0.97 <= m.villous_distance_mean - m.villous_distance_sd
        assert m.villous_distance_mean <= villi.GENERATORS[kind][0]().villus_radius


def test_cli_geometry_writes_json_and_table(shared_tmp, comm, capsys):
    out = shared_tmp / "cli-straight"
    argv = ["geometry", "--kind", "straight", "--size", "6", "--wall-size", "2", "--curvature", "12",
            "--out", str(out)]
    assert main(argv) == 0
    rec = json.loads((out / "morphometry.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == ["morphometry.json", "villus.msh"]
    assert rec["source"]["kind"] == "straight" and rec["source"]["seed"] == 0
    assert set(rec["tags"]) == {"LUMEN", "TISSUE", "INLET", "WALL", "VILLUS", "CUT", "OUTLET_1"}
    mo = rec["morphometry"]
    assert mo["villus_volume"] == pytest.approx(rec["tags"]["LUMEN"] + rec["tags"]["TISSUE"], rel=1e-12)
    assert "exact" not in rec  # never generator values
    text = capsys.readouterr().out
    if comm.rank == 0:
        assert "Villous volume" in text and "Total capillary length" in text
