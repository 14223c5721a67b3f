"""User-surface path (capillary.geometry.surfaces): round trips, inlet rule, bad input.

Round trip (issue 3, Must show): a generated villus is exported as two closed
STL surfaces extended past its cut planes, fed back with the matching planes
and inlet, and every tag's volume/area must agree with the generator's own
mesh within 1 %.  Both meshes approximate the same curved geometry at the
same sizes, so the comparison is between two independent discretisations.
Model building runs on rank 0 (as in the CLI); mesh loading is collective.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mpi4py import MPI

from capillary import mesh as cm
from capillary.cli import EXIT_USER_ERROR, main
from capillary.geometry import surfaces as su
from capillary.geometry import tags, villi
from capillary.geometry.model import GeometryError

trimesh = pytest.importorskip("trimesh")

SIZES = dict(size=4.0, wall_size=1.0, wall_distance=6.0)


def on_root(comm, fn, *args, **kwargs):
    """Run ``fn`` on rank 0; every rank gets its result or its exception."""
    out, err = None, None
    if comm.rank == 0:
        try:
            out = fn(*args, **kwargs)
        except Exception as exc:  # re-raised on every rank below
            err = exc
    err = comm.bcast(err, root=0)
    if err is not None:
        raise err
    return comm.bcast(out, root=0)


def measures(path, comm):
    """Volume of every cell tag and area of every facet tag (WALL over dS)."""
    vm = cm.load_msh(path, comm)
    out = {"LUMEN": cm.volume(vm.mesh, vm.cell_tags, tags.LUMEN),
           "TISSUE": cm.volume(vm.mesh, vm.cell_tags, tags.TISSUE),
           "WALL": cm.area(vm.mesh, vm.facet_tags, tags.WALL, interior=True)}
    for t in (tags.INLET, tags.VILLUS, tags.CUT) + vm.outlet_ids():
        out[tags.facet_name(t)] = cm.area(vm.mesh, vm.facet_tags, t)
    return out


def compare(a: dict, b: dict, rtol: float):
    assert set(a) == set(b), (sorted(a), sorted(b))
    rel = {k: abs(a[k] - b[k]) / abs(b[k]) for k in b}
    bad = {k: v for k, v in rel.items() if v > rtol}
    assert not bad, f"relative differences above {rtol}: {bad}; surfaces {a}; generator {b}"
    return rel


# ------------------------------------------------------------------ fixtures

#: tag -> key of the generator's exact values (BuiltVillus.exact)
EXACT_KEYS = {"LUMEN": "lumen_volume", "TISSUE": "tissue_volume", "WALL": "wall_area", "VILLUS": "villus_area",
              "INLET": "inlet_area", "OUTLET_1": "outlet_area", "CUT": "cut_area"}


@pytest.fixture(scope="module")
def straight(shared_tmp, comm):
    """The straight villus exported as two STL files, and its generator mesh."""
    d = shared_tmp / "straight"
    v, c = d / "villus.stl", d / "capillary.stl"
    info = on_root(comm, su.export_generated, "straight", v, c, size=1.0, capillary_size=0.5)
    gen = d / "generated.msh"
    on_root(comm, villi.generate_msh, "straight", gen, **SIZES)
    return v, c, info, measures(gen, comm)


@pytest.fixture(scope="module")
def straight_rt(straight, shared_tmp, comm):
    """The exported STL files fed back through the CLI (planes z = 0, L; inlet (0, 0, 0))."""
    v, c, info, gen = straight
    out = shared_tmp / "rt-straight"
    argv = ["surfaces", str(v), str(c), "--out", str(out), "--inlet", "0,0,0",
            "--size", str(SIZES["size"]), "--wall-size", str(SIZES["wall_size"]),
            "--wall-distance", str(SIZES["wall_distance"])]
    for z in info["z_planes"]:
        argv += ["--plane", f"0,0,{z},0,0,1"]
    assert main(argv) == 0
    rec = json.loads((out / "surfaces.json").read_text())
    return rec, measures(out / "villus.msh", comm)


def _planes(info):
    return [su.Plane((0.0, 0.0, z), (0.0, 0.0, 1.0)) for z in info["z_planes"]]


# --------------------------------------------------------------- round trips


def test_straight_round_trip_record(straight, straight_rt):
    info = straight[2]
    rec, mine = straight_rt
    assert rec["inlet_rule"] == "point"
    assert [o["group"] for o in rec["openings"]] == ["INLET", "OUTLET_1"]
    np.testing.assert_allclose(rec["openings"][0]["centre_input"], [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(rec["openings"][1]["centre_input"], [0, 0, info["z_planes"][1]], atol=1e-6)
    np.testing.assert_allclose(rec["transform"], np.eye(4), atol=1e-12)
    assert set(mine) == set(EXACT_KEYS), sorted(mine)  # the same tags as the generator's mesh
    assert set(mine) == set(straight[3])


@pytest.mark.parametrize("tag", sorted(EXACT_KEYS))
def test_straight_round_trip_vs_exact(straight, straight_rt, tag):
    """Every tag of the surface-path mesh within 1 % of the exact cylinder values."""
    exact = straight[2]["exact"][EXACT_KEYS[tag]]
    mine = straight_rt[1][tag]
    print(f"{tag}: surfaces {mine:.6g}, exact {exact:.6g}, rel {abs(mine - exact) / exact:.2e}")
    assert abs(mine - exact) <= 0.01 * exact


# the generator's own mesh under-resolves its inlet circle (3.3 % below pi R0^2 at
# wall_size 1.0, while its outlet is 0.6 % below): a villi.py meshing issue, not
# the round trip's; strict, so this flags as soon as it is fixed
_GEN_INLET = pytest.mark.xfail(strict=True, reason="generator mesh: INLET area 3.3 % below exact (villi.py)")


@pytest.mark.parametrize("tag", [pytest.param(t, marks=_GEN_INLET) if t == "INLET" else t
                                 for t in sorted(EXACT_KEYS)])
def test_straight_round_trip_vs_generator_mesh(straight, straight_rt, tag):
    """Every tag of the surface-path mesh within 1 % of the generator's mesh (same sizes)."""
    gen = straight[3][tag]
    mine = straight_rt[1][tag]
    print(f"{tag}: surfaces {mine:.6g}, generator mesh {gen:.6g}, rel {abs(mine - gen) / gen:.2e}")
    assert abs(mine - gen) <= 0.01 * gen


def test_rotated_round_trip_transform_maps_back(straight, straight_rt, shared_tmp, comm):
    """A rigid motion of the input is undone by the recorded transform: the
    volumes and areas of every tag match the unrotated run, and the inverse
    transform maps the mesh's wall nodes back onto the input capillary."""
    v, c, info, gen = straight
    d = shared_tmp / "rotated"
    rng = np.random.default_rng(7)
    from scipy.spatial.transform import Rotation

    Q = np.eye(4)
    Q[:3, :3] = Rotation.random(random_state=3).as_matrix()
    Q[:3, 3] = rng.uniform(-50, 50, 3)

    def prepare():
        d.mkdir(parents=True, exist_ok=True)
        for src, dst in ((v, d / "villus.stl"), (c, d / "capillary.stl")):
            m = trimesh.load(str(src), force="mesh")
            m.apply_transform(Q)
            m.export(str(dst))

    on_root(comm, prepare)
    planes = [su.Plane(tuple(su.transform_point(Q, p.point)), tuple(Q[:3, :3] @ p.normal)) for p in _planes(info)]
    inlet = tuple(su.transform_point(Q, info["inlet_point"]))
    rec = on_root(comm, su.surfaces_to_msh, d / "villus.stl", d / "capillary.stl", planes, d / "out",
                  inlet=inlet, **SIZES)
    T = np.asarray(rec["transform"])
    M = T @ Q  # generator frame -> model frame: at most a turn about z
    np.testing.assert_allclose(M[2, :3], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(M[:3, 2], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(M[:3, 3], 0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rec["inverse"]) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rec["openings"][0]["centre_input"], inlet, atol=1e-6)

    def wall_nodes_back_on_input():
        import meshio

        m = meshio.read(str(d / "out" / "villus.msh"))
        tri = np.vstack([b.data for b in m.cells if b.type == "triangle"])
        phys = np.concatenate([m.cell_data["gmsh:physical"][i] for i, b in enumerate(m.cells) if b.type == "triangle"])
        nodes = np.unique(tri[phys == tags.WALL])
        xyz = (np.c_[m.points[nodes], np.ones(len(nodes))] @ np.asarray(rec["inverse"]).T)[:, :3]
        cap = trimesh.load(str(d / "capillary.stl"), force="mesh")
        _, dist, _ = trimesh.proximity.closest_point(cap, xyz[:: max(1, len(xyz) // 300)])
        return float(dist.max())

    dmax = on_root(comm, wall_nodes_back_on_input)
    print(f"rotated: max distance of mapped-back wall nodes to the input capillary surface {dmax:.2e} um")
    assert dmax < 1e-6
    mine = measures(d / "out" / "villus.msh", comm)
    rel = compare(mine, straight_rt[1], 0.01)
    print("rotated vs unrotated, relative differences:", {k: f"{r:.2e}" for k, r in rel.items()})


# --------------------------------------------------------------- inlet rule


def _y_capillary(path, mirror=1.0, radius=3.0):
    """A Y-shaped capillary: three straight branches from openings on z = 0
    (extended to z = -4) meeting at a junction; branches B, C make a small
    angle (~17 deg) and A is nearly opposite: the rule makes A the inlet."""
    import gmsh

    J = np.array([0.0, 0.0, 50.0])
    ends = [np.array([-20.0 * mirror, 0, 0]), np.array([15.0 * mirror, 8, 0]), np.array([15.0 * mirror, -8, 0])]
    with villi.gmsh_session():
        gmsh.model.add("y")
        occ = gmsh.model.occ
        vols = []
        for e in ends:
            a = e + (e - J) * (4.0 / 50.0)  # past the plane z = 0, down to z = -4
            vols.append((3, occ.addCylinder(*J, *(a - J), radius)))
        vols.append((3, occ.addSphere(*J, radius)))
        out, _ = occ.fuse(vols[:1], vols[1:])
        occ.synchronize()
        su.write_occ_surface(out, path, 0.8)
    return ends


def _box_villus(path, lo=(-40, -40, -8), hi=(40, 40, 75)):
    m = trimesh.creation.box(bounds=[lo, hi])
    m = m.subdivide_to_size(8.0)
    m.export(str(path))


@pytest.mark.parametrize("mirror", [1.0, -1.0])
def test_inlet_by_branching_angle(shared_tmp, comm, mirror):
    import gmsh

    d = shared_tmp / f"y{mirror:+.0f}"

    def run():
        d.mkdir(parents=True, exist_ok=True)
        ends = _y_capillary(d / "capillary.stl", mirror)
        _box_villus(d / "villus.stl")
        with villi.gmsh_session():
            sm = su.build_surface_model(d / "villus.stl", d / "capillary.stl",
                                        [su.Plane((0, 0, 0), (0, 0, 1))], inlet=None)
            names = sorted(n for n in sm.groups)
            inlet_area = sum(gmsh.model.mesh.getElementsByType(2, s)[0].size for s in sm.groups["INLET"])
        return ends, sm.openings[sm.inlet_index].centre, sm.inlet_rule, sm.inlet_scores, names, inlet_area

    ends, centre, rule, scores, names, n_inlet = on_root(comm, run)
    assert rule == "branching-angle"
    assert n_inlet > 0
    assert {"INLET", "OUTLET_1", "OUTLET_2", "WALL", "VILLUS", "CUT", "LUMEN", "TISSUE"} <= set(names)
    # the opening of branch A is the inlet (its centre is where A crosses z = 0)
    np.testing.assert_allclose(centre[:2], ends[0][:2], atol=0.5)
    # the daughters B, C make the smallest angle, by a clear margin
    assert sorted(scores)[1] - min(scores) > 15.0, scores
    print(f"branching angles seen by each candidate inlet (deg), mirror {mirror}: {np.round(scores, 1)}")


def test_inlet_rule_explicit_point_and_two_openings():
    loop = np.zeros((3, 3))
    ops = [su.Opening(0, (0.0, 0.0, 0.0), 1.0, loop), su.Opening(1, (0.0, 0.0, 100.0), 1.0, loop)]
    assert su.choose_inlet(ops, (0.0, 0.0, 90.0)) == (1, "point", None)
    assert su.choose_inlet(ops, (0.0, 0.0, 10.0)) == (0, "point", None)
    # two openings, no point: deterministic (lowest z, then x, then y), whatever the order
    assert su.choose_inlet(ops)[:2] == (0, "deterministic")
    assert su.choose_inlet(ops[::-1])[:2] == (1, "deterministic")


# --------------------------------------------------------------- bad input


def _cyl(path, r, z0, z1, x=0.0, sections=48):
    m = trimesh.creation.cylinder(radius=r, segment=[[x, 0, z0], [x, 0, z1]], sections=sections)
    m.export(str(path))
    return path


@pytest.fixture
def good(tmp_path):
    return _cyl(tmp_path / "villus.stl", 15, -10, 110), _cyl(tmp_path / "capillary.stl", 5, -5, 105)


TWO = [su.Plane((0, 0, 0), (0, 0, 1)), su.Plane((0, 0, 100), (0, 0, 1))]


def _expect(tmp_path, villus, capillary, planes, match):
    out = tmp_path / "out"
    with pytest.raises(GeometryError, match=match) as info:
        su.surfaces_to_msh(villus, capillary, planes, out, inlet=(0, 0, 0))
    assert not out.exists() or not any(out.iterdir()), "bad input must leave no output files"
    return str(info.value)


def test_bad_not_closed(tmp_path, good):
    m = trimesh.load(str(good[0]), force="mesh")
    m.update_faces(np.arange(len(m.faces)) != 0)
    m.export(str(tmp_path / "open.stl"))
    _expect(tmp_path, tmp_path / "open.stl", good[1], TWO, r"villus surface .* is not closed \(not watertight\)")


def test_bad_self_intersecting(tmp_path, good):
    a = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    b = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    b.apply_translation([3.0, 0, 50])
    a.apply_translation([0, 0, 50])
    trimesh.util.concatenate([a, b]).export(str(tmp_path / "si.stl"))
    _expect(tmp_path, good[0], tmp_path / "si.stl", TWO, r"capillary surface .* is self-intersecting")


def test_bad_capillary_not_inside(tmp_path, good):
    # crosses the villous surface
    _cyl(tmp_path / "out1.stl", 5, -5, 105, x=12.0)
    _expect(tmp_path, good[0], tmp_path / "out1.stl", TWO, r"capillary is not inside the villus.*cross")
    # entirely outside
    _cyl(tmp_path / "out2.stl", 5, -5, 105, x=40.0)
    _expect(tmp_path, good[0], tmp_path / "out2.stl", TWO, r"capillary is not inside the villus.*outside")


def test_bad_plane_misses_a_surface(tmp_path, good):
    planes = [su.Plane((0, 0, 0), (0, 0, 1)), su.Plane((0, 0, 500), (0, 0, 1))]
    _expect(tmp_path, good[0], good[1], planes, r"cut plane 2 .* misses the villus surface")
    short = _cyl(tmp_path / "short.stl", 5, 20, 80)  # inside, but no plane reaches it
    _expect(tmp_path, good[0], short, TWO, r"cut plane 1 .* misses the capillary surface")


def test_bad_fewer_than_two_openings(tmp_path, good):
    blind = _cyl(tmp_path / "blind.stl", 5, -5, 60)  # crosses z = 0 only: one opening
    _expect(tmp_path, good[0], blind, [TWO[0]], r"found 1 lumen opening\(s\)")


def test_bad_planes_not_parallel(tmp_path, good):
    planes = [su.Plane((0, 0, 0), (0, 0, 1)), su.Plane((0, 0, 100), (0, 0.1, 1))]
    _expect(tmp_path, good[0], good[1], planes, r"not parallel \(angle 5.7\d* deg")


def test_bad_degenerate_size(tmp_path, good):
    flat = trimesh.creation.box(bounds=[[-15, -15, -10], [15, 15, -10 + 1e-9]])
    flat.export(str(tmp_path / "flat.stl"))
    _expect(tmp_path, tmp_path / "flat.stl", good[1], TWO, r"degenerate size")
    planes = [su.Plane((0, 0, 50), (0, 0, 1)), su.Plane((0, 0, 50), (0, 0, -1))]
    _expect(tmp_path, good[0], good[1], planes, r"degenerate size: the two cut planes coincide")


def test_cli_bad_input_exit_code_and_no_files(tmp_path, good, comm):
    if comm.size > 1:
        pytest.skip("tmp_path differs between ranks")
    missing = tmp_path / "nope.stl"
    out = tmp_path / "cli-out"
    assert main(["surfaces", str(missing), str(good[1]), "--plane", "0,0,0,0,0,1", "--out", str(out)]) \
        == EXIT_USER_ERROR
    assert main(["surfaces", str(good[0]), str(good[1]), "--plane", "0,0,0,0,0,1,2", "--out", str(out)]) \
        == EXIT_USER_ERROR
    assert main(["surfaces", str(good[0]), str(good[1]), "--plane", "0,0,0,0,0,1",
                 "--plane", "0,0,100,1,0,0", "--out", str(out)]) == EXIT_USER_ERROR
    assert not out.exists() or not any(out.iterdir())
