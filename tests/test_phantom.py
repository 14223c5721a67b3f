"""Synthetic label stacks (capillary.geometry.phantom) against the generators' exact values.

Serial, fast: the straight villus is shortened to L = 50 um (its relative volume
errors do not depend on L: every slice between the planes has the same cross-
section) and its surfaces are exported once per element size and shared.
"""

import json
import math

import numpy as np
import pytest

from capillary.geometry import phantom as ph
from capillary.geometry import villi

P = villi.StraightParams(length=50.0)  # R0 = 5, Rv = 15 um
#: a stratified 4 x 4 set of grid positions (x, y offsets in voxels): the digitisation error of
#: one stack depends on where the grid lies; the rms over these is a stable measure of it
OFFSETS = [((i + 0.5) / 4 + 0.0618, (j + 0.5) / 4 + 0.0414) for i in range(4) for j in range(4)]


@pytest.fixture(scope="module")
def surf1():
    """straight, exported with element size 1 um (the default for 1 um voxels)."""
    return ph.export_surfaces("straight", P, extend=6.0, size=1.0)


@pytest.fixture(scope="module")
def surf05():
    """straight, exported with element size 0.5 um (the default for 0.5 um voxels)."""
    return ph.export_surfaces("straight", P, extend=6.0, size=0.5)


@pytest.fixture(scope="module")
def clean1(surf1):
    return ph.voxelise("straight", P, spacing=(1.0, 1.0, 1.0), surfaces=surf1, keep_occupancy=True)


def _errors(stack):
    v, ex = stack.volumes(), stack.exact
    return v["lumen"] / ex["lumen_volume"] - 1.0, v["villus"] / ex["villus_volume"] - 1.0


# ------------------------------------------------------------------ the voxeliser itself


def _box(x0, x1, y0, y1, z0, z1):
    """12 triangles of an axis-aligned box; the bottom split along (x1, y0)-(x0, y1), the top
    along (x0, y0)-(x1, y1)."""
    c = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)], float)
    f = [(0, 2, 1), (1, 2, 3), (4, 5, 7), (4, 7, 6),  # bottom, top
         (0, 1, 4), (1, 5, 4), (2, 6, 3), (3, 6, 7), (0, 4, 2), (2, 4, 6), (1, 3, 5), (3, 7, 5)]
    return c[np.array(f)]


def test_occupancy_of_a_box_is_exact():
    # x, y faces between the sample columns (2 per voxel, at +-0.25), z faces anywhere: the
    # occupancy is (columns inside / 4) * (exact z overlap / dz)
    tri = _box(-0.6, 1.1, -0.1, 0.6, 0.3, 2.6)
    occ, _ = ph._occupancy(tri, (4, 3, 3), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 2)
    fx = np.array([1.0, 0.5, 0.0])  # voxels x = 0, 1, 2: columns -0.25|0.25, 0.75|1.25, 1.75|2.25
    fy = np.array([0.5, 0.0, 0.0])  # y: -0.25 out, 0.25 in | 0.75 out
    fz = np.array([0.2, 1.0, 1.0, 0.1])
    assert np.allclose(occ, fz[:, None, None] * fy[None, :, None] * fx[None, None, :], atol=1e-6)


def test_columns_through_an_edge_are_recast(monkeypatch):
    # no sub-voxel shift: the columns (+-0.25, +-0.25) lie EXACTLY on the top or bottom diagonal,
    # so they first cross the box an odd number of times; they must be re-cast nearby
    monkeypatch.setattr(ph, "_SHIFT", (0.0, 0.0))
    tri = _box(-1.0, 1.0, -1.0, 1.0, 0.0, 2.0)
    occ, info = ph._occupancy(tri, (2, 4, 4), (0.5, 0.5, 1.0), (-0.75, -0.75, 0.5), 1)
    assert info["recast"] > 0
    assert np.allclose(occ, 1.0, atol=1e-6)  # columns -0.75 .. 0.75, slices 0..2: all inside


def test_occupancy_of_a_tilted_polyhedron():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    m.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1.0, 0.3, 0.2]))
    tri = np.asarray(m.triangles, float)
    occ, info = ph._occupancy(tri, (20, 20, 20), (0.5, 0.5, 0.5), (-4.75, -4.75, -4.75), 6)
    assert info["recast"] == 0
    # the sampling in x, y only: measured -0.02 %
    assert occ.sum() * 0.125 == pytest.approx(m.volume, rel=1e-3)
    assert occ.min() >= 0.0 and occ.max() <= 1.0


# --------------------------------------------------------------------- volumes vs CAD


@pytest.mark.parametrize("spacing, which, tol", [
    # measured at the default grid position: lumen +0.59 %, villus +0.16 %
    ((1.0, 1.0, 1.0), "surf1", (0.018, 0.005)),
    # measured: lumen +0.90 %, villus +0.30 % (the same xy grid as below; z is integrated exactly)
    ((0.5, 0.5, 0.5), "surf05", (0.027, 0.009)),
    ((0.5, 0.5, 1.0), "surf05", (0.027, 0.009)),
])
def test_voxel_volumes_against_cad(spacing, which, tol, request):
    surf = request.getfixturevalue(which)
    st = ph.voxelise("straight", P, spacing=spacing, surfaces=surf)
    el, ev = _errors(st)
    assert abs(el) < tol[0] and abs(ev) < tol[1], (el, ev)
    assert st.labels.dtype == np.uint8 and set(np.unique(st.labels)) == {0, 1, 2}
    # faceting: the exported surfaces lie on average < 1.5 % of a voxel inside the CAD ones
    # (measured 1.1 % lumen, 0.3 % villus at 1 um; 0.6 %, 0.2 % at 0.5 um)
    for f in st.facet.values():
        assert 0.0 < f["displacement_per_voxel"] < 0.015


def test_voxel_volume_error_shrinks_with_the_voxel_size(surf1, surf05):
    rms = {}
    for spacing, surf in (((1.0, 1.0, 1.0), surf1), ((0.5, 0.5, 0.5), surf05), ((0.5, 0.5, 1.0), surf05)):
        e = np.array([_errors(ph.voxelise("straight", P, spacing=spacing, surfaces=surf, offset=o))
                      for o in OFFSETS])
        rms[spacing] = np.sqrt((e ** 2).mean(axis=0))
    # measured rms over the 16 grid positions (lumen, villus): 1 um 1.86 %, 0.25 %;
    # 0.5 um 0.56 %, 0.11 % (also 0.5 x 0.5 x 1: z is integrated exactly)
    assert np.all(rms[(1.0, 1.0, 1.0)] < [0.056, 0.0075])
    assert np.all(rms[(0.5, 0.5, 0.5)] < [0.017, 0.0034])
    assert np.all(rms[(0.5, 0.5, 1.0)] < [0.017, 0.0034])
    # halving the voxel: measured ratios 0.30 (lumen) and 0.46 (villus)
    assert np.all(rms[(0.5, 0.5, 0.5)] < 0.75 * rms[(1.0, 1.0, 1.0)])


def test_branched_volumes_and_openings():
    st = ph.voxelise("branched", spacing=(1.0, 1.0, 1.0))
    el, ev = _errors(st)
    # measured: lumen -0.07 %, villus +0.37 % (of which +0.08 % is the CAD value's own error:
    # OCC's volume of the ellipsoidal cap, cap_height != villus_radius, is 0.08 % low)
    assert abs(el) < 0.01 and abs(ev) < 0.011, (el, ev)
    from scipy import ndimage

    first = st.labels[0]
    assert ndimage.label(first == 2)[1] == 3  # inlet and two outlets, cut open by the first slice
    assert np.all(st.labels[-1] == 0)  # margin above the top of the bulb
    # the inlet point (x, y) on the first slice is lumen (x, y not swapped: inlet at y = -10)
    k, j, i = st.index((st.inlet_point[0], st.inlet_point[1], st.voxel_centres_z()[0]))
    assert k == 0 and first[j, i] == 2
    assert st.section == (0.0, math.inf)


# ---------------------------------------------------------------------------- axes


def test_axes_and_slices(surf1, clean1):
    st = clean1
    nz, ny, nx = st.shape
    # x, y: the villus (|x|, |y| <= 15) plus 3 um of margin on every side
    x, y, z = st.voxel_centres_x(), st.voxel_centres_y(), st.voxel_centres_z()
    assert x[0] <= -18 and x[-1] >= 18 and x[1] > -18 and x[-2] < 18
    assert y[0] <= -18 and y[-1] >= 18
    # z: the cut planes on voxel boundaries, the stack ending inside the extensions
    assert st.section == (0.0, 50.0)
    assert z[0] - 0.5 < 0.0 and z[0] - 0.5 > -3.0 and z[-1] + 0.5 > 50.0 and z[-1] + 0.5 < 53.0
    assert np.all(np.isclose(np.abs(np.round(z - 0.5) - (z - 0.5)), 0.0))
    # the straight villus has its axis along z: the same disc in every slice, centred on x = y = 0
    for lab in (st.labels[0], st.labels[nz // 2], st.labels[-1]):
        jj, ii = np.nonzero(lab == 2)
        assert lab[jj, ii].size > 50
        cx, cy = st.physical(np.stack([np.zeros_like(jj), jj, ii], axis=1)).mean(axis=0)[:2]
        assert abs(cx) < 0.1 and abs(cy) < 0.1
        assert np.any(lab == 1) and np.any(lab == 0)  # first and last slices cut villus and lumen
    # physical() and index() are inverse; (k, j, i) -> origin + (i dx, j dy, k dz)
    assert np.allclose(st.physical((2, 3, 4)), np.asarray(st.origin) + [4.0, 3.0, 2.0])
    assert tuple(st.index(st.physical((2, 3, 4)))) == (2, 3, 4)
    # anisotropic z: half the slices
    st2 = ph.voxelise("straight", P, spacing=(1.0, 1.0, 2.0), surfaces=surf1)
    assert st2.shape[1:] == (ny, nx) and abs(st2.shape[0] - nz / 2) <= 1
    assert np.any(st2.labels[0] == 2) and np.any(st2.labels[0] == 1)
    # anisotropic in the plane: dy = dx / 2 doubles the y (second) axis, not x
    st3 = ph.voxelise("straight", P, spacing=(1.0, 0.5, 1.0), surfaces=surf1)
    assert st3.shape[0] == nz and st3.shape[2] == nx and abs(st3.shape[1] - 2 * ny) <= 2


def test_bad_settings(surf1):
    with pytest.raises(ValueError, match="extend"):
        ph.voxelise("straight", P, spacing=(1.0, 1.0, 4.0), surfaces=surf1)  # 4 um slices, 3 um extension
    with pytest.raises(ValueError, match="surfaces"):
        ph.voxelise("straight", P, seed=1, spacing=(1.0, 1.0, 1.0), surfaces=surf1)
    with pytest.raises(ValueError, match="spacing"):
        ph.voxelise("straight", P, spacing=(1.0, 0.0, 1.0), surfaces=surf1)


# -------------------------------------------------------------------- blur and noise


def test_noise_is_deterministic_and_near_the_surface(surf1, clean1):
    from scipy import ndimage

    a = ph.relabel(clean1, noise=0.1, noise_seed=7)
    b = ph.relabel(clean1, noise=0.1, noise_seed=7)
    c = ph.relabel(clean1, noise=0.1, noise_seed=8)
    assert np.array_equal(a.labels, b.labels) and not np.array_equal(a.labels, c.labels)
    direct = ph.voxelise("straight", P, spacing=(1.0, 1.0, 1.0), surfaces=surf1, noise=0.1, noise_seed=7)
    assert np.array_equal(direct.labels, a.labels)
    flipped = a.labels != clean1.labels
    assert flipped.sum() > 100
    # distance (voxels) of every flipped voxel from the clean boundary (voxels with a differently
    # labelled 6-neighbour): noise only flips voxels whose occupancy is near 1/2
    lab = clean1.labels
    edge = np.zeros(lab.shape, bool)
    for ax in range(3):
        d = np.diff(lab, axis=ax) != 0
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(None, -1), slice(1, None)
        edge[tuple(lo)] |= d
        edge[tuple(hi)] |= d
    dist = ndimage.distance_transform_edt(~edge)
    assert dist[flipped].max() <= 2.0
    # volumes: measured changes lumen -0.05 %, villus +0.13 % (noise 0.1, seed 7; seed 8: -0.33 %,
    # +0.10 %); a noise s.d. of 0.2 would flip 0.6 % of ALL voxels (2.5 sigma), lumen +10 %
    for st in (a, c):
        d = np.array(_errors(st)) - np.array(_errors(clean1))
        assert np.all(np.abs(d) < [0.01, 0.004]), d


def test_blur(clean1):
    sigma = 1.0
    st = ph.relabel(clean1, blur=sigma)
    assert st.settings["blur"] == sigma
    assert np.array_equal(st.labels, ph.relabel(clean1, blur=sigma).labels)
    assert (st.labels != clean1.labels).any()
    # a Gaussian PSF moves the 1/2 level of a disc of radius R inward by ~ sigma^2 / (2 R): the
    # area changes by -sigma^2 / R^2, -4 % for the lumen (R0 = 5), -0.44 % for the villus (15);
    # measured -4.46 % and -0.42 % relative to the clean stack
    d = np.array(_errors(st)) - np.array(_errors(clean1))
    theory = -sigma ** 2 / np.array([P.radius, P.radius + P.thickness]) ** 2
    assert np.all(np.abs(d - theory) < [0.015, 0.0015]), (d, theory)


# ---------------------------------------------------------------------------- output


def test_write_tiff_round_trip(surf1, tmp_path):
    import tifffile

    st = ph.voxelise("straight", P, spacing=(0.5, 0.75, 1.5), surfaces=surf1)
    p = ph.write_tiff(st, tmp_path / "phantom.tif")
    with tifffile.TiffFile(p) as tif:
        arr = tif.asarray()
        md = tif.imagej_metadata
        page = tif.pages[0]
        xr, yr = page.tags["XResolution"].value, page.tags["YResolution"].value
    assert arr.dtype == np.uint8 and arr.shape == st.shape and np.array_equal(arr, st.labels)
    assert md["spacing"] == pytest.approx(1.5) and md["unit"] == "um"
    assert xr[1] / xr[0] == pytest.approx(0.5, rel=1e-6) and yr[1] / yr[0] == pytest.approx(0.75, rel=1e-6)
    assert p.stat().st_size < max(st.labels.nbytes / 10, 2048)  # zlib: labels compress well
    from capillary.geometry import imageio

    back = imageio.read_image(p)                 # the origin comes back: voxels where the generator has them
    assert back.spacing == pytest.approx((0.5, 0.75, 1.5)) and back.origin == pytest.approx(st.origin, abs=1e-9)

    q = ph.write_npy(st, tmp_path / "phantom.npy")
    assert np.array_equal(np.load(q), st.labels)
    r = ph.write_truth(st, tmp_path / "phantom.json")
    t = json.loads(r.read_text())
    assert t["spacing_xyz_um"] == [0.5, 0.75, 1.5] and t["shape_zyx"] == list(st.shape)
    assert t["origin_xyz_um"] == pytest.approx(list(st.origin)) and t["z_planes"] == [0.0, 50.0]
    assert t["exact"]["lumen_volume"] == pytest.approx(math.pi * 25 * 50)
    assert t["params"]["length"] == 50.0 and t["labels"] == {"background": 0, "tissue": 1, "lumen": 2}
