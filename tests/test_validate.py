"""validate() against trees broken on purpose: every way of breaking DESIGN.md's
contract is an InvalidBVH naming the broken node, for the binary and the wide layouts,
never a pass, a crash or a huge allocation (some of these once passed or failed in
numpy: a review's mutation fuzz)."""
import numpy as np
import pytest

import bvhcl
from bvhcl import scenes

MESH = scenes.icosphere(2)


def _binary():
    return bvhcl.build(MESH, method="binned_sah")


def _rebuilt(tree, nodes=None, prim_ids=None):
    nodes = tree.nodes.copy() if nodes is None else nodes
    prim_ids = tree.prim_ids.copy() if prim_ids is None else prim_ids
    if isinstance(tree, bvhcl.WideBVH):
        return bvhcl.WideBVH(tree.mesh, nodes, prim_ids, tree.width, tree.depth, tree.method,
                             tree.source_method, tree.cost, tree.policy)
    return bvhcl.BVH(tree.mesh, nodes, prim_ids, tree.depth, tree.method, tree.options,
                     tree.cost, tree.policy)


def _first_leaf(nodes):
    return int(np.flatnonzero(nodes["count"] > 0)[0])


def _inner_child(nodes):
    """An inner node other than the root."""
    return int(np.flatnonzero(nodes["count"] == 0)[1])


def _set(field, pick, value):
    """A mutation: nodes[field][pick(nodes)] = value(nodes)."""
    def mutate(n):
        n[field][pick(n)] = value(n) if callable(value) else value
    return mutate


BINARY = {
    "child_backwards": (_set("first", _inner_child, 1), "child index not greater"),
    "child_past_end": (_set("first", lambda n: 0, lambda n: len(n) - 1), "past the last node"),
    "leaf_past_end": (_set("first", _first_leaf, MESH.n_faces), "past the end of prim_ids"),
    "nan_box": (_set("lo", lambda n: 3, np.nan), "NaN in bounds"),
    "shrunk_leaf": (_set("hi", _first_leaf, lambda n: n["lo"][_first_leaf(n)]),
                    "does not contain its triangles"),
    "grown_root": (_set("lo", lambda n: 0, -1e30), "node 0: box .* looser than its contents"),
    "grown_inner": (_set("hi", _inner_child, np.inf), "does not contain its child.s box"),
}


@pytest.mark.parametrize("case", list(BINARY))
def test_binary_mutations(case):
    tree = _binary()
    tree.validate()
    nodes = tree.nodes.copy()
    mutate, match = BINARY[case]
    mutate(nodes)
    with pytest.raises(bvhcl.InvalidBVH, match=match):
        _rebuilt(tree, nodes).validate()


def test_uncovered_slot_names_the_leaf_beside_it():
    tree = _binary()
    nodes = tree.nodes.copy()
    leaves = np.flatnonzero(nodes["count"] > 1)
    k = int(leaves[len(leaves) // 2])
    nodes["count"][k] -= 1                   # its last slot now belongs to no leaf
    with pytest.raises(bvhcl.InvalidBVH, match=f"node {k}: primitive slot "
                       f"{nodes['first'][k] + nodes['count'][k]} is covered by 0 leaves"):
        _rebuilt(tree, nodes).validate()


@pytest.mark.parametrize("width", [4, 8])
def test_wide_mutations(width):
    wide = _binary().collapse(width)
    wide.validate()
    nodes = wide.nodes.copy()
    nodes["lo_x"][0, nodes["child"][0] != 0xFFFFFFFF] = -1e30
    with pytest.raises(bvhcl.InvalidBVH, match="wide node 0, slot .* looser"):
        _rebuilt(wide, nodes).validate()
    nodes = wide.nodes.copy()
    r, c = np.argwhere(nodes["count"] > 1)[0]
    nodes["count"][r, c] -= 1
    with pytest.raises(bvhcl.InvalidBVH, match=f"wide node {r}, slot {c}: primitive slot"):
        _rebuilt(wide, nodes).validate()
    # a few ulps of outward rounding are allowed (the contract's "growing by rounding")
    nodes = wide.nodes.copy()
    used = nodes["child"][0] != 0xFFFFFFFF
    nodes["hi_z"][0, used] = np.nextafter(nodes["hi_z"][0, used], np.float32(np.inf))
    _rebuilt(wide, nodes).validate()


@pytest.mark.parametrize("wide", [False, True])
def test_prim_ids_dtype_and_range(wide, tmp_path):
    """int64 prim_ids passed and traced the wrong faces; an id past the faces made the
    wide check count 2^32 bins (a 32 GiB allocation, from a corrupt file too)."""
    tree = _binary().collapse(8) if wide else _binary()
    with pytest.raises(bvhcl.InvalidBVH, match="prim_ids have dtype int64"):
        _rebuilt(tree, prim_ids=tree.prim_ids.astype(np.int64)).validate()
    bad = tree.prim_ids.copy()
    bad[0] = 0xFFFFFFFF
    with pytest.raises(bvhcl.InvalidBVH, match="prim_ids: entry 0 is 4294967295"):
        _rebuilt(tree, prim_ids=bad).validate()
    tree.save(tmp_path / "t.npz")
    with np.load(tmp_path / "t.npz") as z:
        data = {k: z[k] for k in z.files}
    data["prim_ids"] = bad
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ValueError, match="corrupt bvhcl .*past the"):
        bvhcl.load(tmp_path / "bad.npz")


def test_rounding_growth_is_allowed():
    tree = _binary()
    nodes = tree.nodes.copy()
    nodes["lo"] = np.nextafter(nodes["lo"], np.float32(-np.inf))
    nodes["hi"] = np.nextafter(np.nextafter(nodes["hi"], np.float32(np.inf)), np.float32(np.inf))
    _rebuilt(tree, nodes).validate()
