"""Property-based tests (hypothesis) for every builder and layout: random small meshes,
degenerate and axis-aligned ones included, give a valid tree whose hits equal the float64
brute-force reference (up to the float32 conditioning of each ray, bvhcl.stress)."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bvhcl
from bvhcl import stress
from bvhcl.reference import brute_force

from helpers import check_contract

METHODS = bvhcl.methods()
SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# Coordinates on a coarse binary grid (exact in float32): collinear and repeated corners,
# shared edges, axis-aligned faces and rays through exact vertices come up often.
grid = st.integers(-4, 4).map(lambda k: k * 0.25)
anyf = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@st.composite
def scenes_and_rays(draw, coord):
    nv = draw(st.integers(3, 12))
    v = np.array(draw(st.lists(st.tuples(coord, coord, coord), min_size=nv, max_size=nv)), np.float32)
    nf = draw(st.integers(1, 24))
    f = np.array(draw(st.lists(st.tuples(*[st.integers(0, nv - 1)] * 3), min_size=nf, max_size=nf)))
    nr = draw(st.integers(1, 32))
    o = np.array(draw(st.lists(st.tuples(coord, coord, coord), min_size=nr, max_size=nr)), np.float32) * 3
    dcomp = st.integers(-2, 2).map(float)          # zeros: axis-parallel and zero-length rays
    d = np.array(draw(st.lists(st.tuples(dcomp, dcomp, dcomp), min_size=nr, max_size=nr)), np.float32)
    return bvhcl.Mesh(v, f), o, d


def check(method, mesh, o, d):
    bvh = bvhcl.build(mesh, method=method, leaf_size=2)
    bvh.validate()
    check_contract(bvh, mesh)
    with np.errstate(invalid="ignore", divide="ignore"):
        want = brute_force(mesh, o, d)
    for name, tree in stress.layouts(bvh):
        assert not isinstance(tree, Exception), f"{name}: {tree}"
        tree.validate()
        hits = tree.intersect(o, d)
        wrong = stress.wrong_rays(mesh, o, d, 0.0, np.inf, hits, want)
        assert not wrong.any(), (name, np.flatnonzero(wrong), hits, want, mesh.vertices.tolist(), mesh.faces.tolist())
        assert np.isfinite(hits.t[hits.prim >= 0]).all()
        assert not np.isnan(hits.u).any() and not np.isnan(hits.v).any()
        assert not hits.prim[mesh.degenerate_mask()[np.maximum(hits.prim, 0)] & (hits.prim >= 0)].size
        occ = tree.occluded(o, d)
        assert (occ | ~(hits.prim >= 0)).all(), name     # every closest hit is occluded


@pytest.mark.parametrize("method", METHODS)
@SETTINGS
@given(st.one_of(scenes_and_rays(grid), scenes_and_rays(anyf)))
def test_random_meshes(method, data):
    check(method, *data)


@st.composite
def packet_rays(draw, coord):
    """scenes_and_rays with rays a packet runs as one: every direction in one octant,
    and half the time all parallel (one dominant axis too)."""
    mesh, o, d = draw(scenes_and_rays(coord))
    sign = np.array(draw(st.tuples(*[st.sampled_from([-1.0, 1.0])] * 3)), np.float32)
    d = np.abs(d) * sign
    if draw(st.booleans()):
        d[:] = d[0]
    return mesh, o, d


@pytest.mark.parametrize("method", ["binned_sah", "ploc"])
@SETTINGS
@given(st.one_of(packet_rays(grid), packet_rays(anyf)))
def test_random_meshes_in_packets(method, data):
    """The packet traversal (forced on every query) against float64 brute force and
    the single-ray traversal, both widths."""
    from bvhcl.reference import compare_hits
    mesh, o, d = data
    bvh = bvhcl.build(mesh, method=method, leaf_size=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        want = brute_force(mesh, o, d)
    coherent = bvhcl.wide.coherent
    bvhcl.wide.coherent = lambda d: True
    try:
        for width in (4, 8):
            tree = bvh.collapse(width)
            hits = tree.intersect(o, d)
            wrong = stress.wrong_rays(mesh, o, d, 0.0, np.inf, hits, want)
            assert not wrong.any(), (width, np.flatnonzero(wrong), hits, want)
            single = tree.intersect(o, d, packets=False)
            assert compare_hits(hits, single, rtol=1e-6)["mismatches"] == 0, width
            assert (tree.occluded(o, d) == tree.occluded(o, d, packets=False)).all(), width
    finally:
        bvhcl.wide.coherent = coherent
