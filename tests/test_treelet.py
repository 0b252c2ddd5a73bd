"""Treelet restructuring (bvhcl/treelet.py, kernels/treelet.cl), PLOC's default last
pass and LBVH's option: the split table, a numpy model of the pass (the same treelets,
the same optimal arrangement, the same acceptance rule) on both builders' raw trees and
on random raw trees (where it also never raises the SAH over two rounds and leaves
finalize's bottom-up results), the stress scenes over 0-3 rounds, the rebuild without
the pass of a tree it made too deep, and its option's errors. Bit-identical results on
both PoCL devices: test_device.py; its bottom-up results against finalize's, on both
hand-off paths: test_lbvh_ploc.py."""
import warnings

import numpy as np
import pytest

import bvhcl
from bvhcl import geometry, scenes, treelet
from bvhcl.builders import BUILDERS, LeafPolicy, collapse_rule
from bvhcl.cost import CostModel, box_areas
from bvhcl.device import Timer
from bvhcl.finalize import raw_bottom_up

from helpers import check_build, nested_triangles

RAW_LEAF = 0x80000000


def test_split_table_lists_every_split_once():
    pairs, first = treelet.split_table(7)
    pairs = pairs.reshape(-1, 2).astype(int)
    n_real = 0
    for s in range(1, 128):
        got = [tuple(p) for p in pairs[first[s]:first[s + 1]] if p[0] or p[1]]
        low = s & -s
        want = {(a, s ^ a) for a in range(1, s) if a & s == a and a & low and a != s}
        assert len(got) == len(want) == (2 ** (bin(s).count("1") - 1) - 1 if s & (s - 1) else 0)
        assert set(got) == want
        assert (first[s + 1] - first[s]) % 4 == 0
        n_real += len(got)
    assert n_real == 966


def _area(lo, hi):
    return float(box_areas(np.asarray(lo)[None], np.asarray(hi)[None])[0])


class _Model:
    """The pass in float64 over a raw tree: node -> (lo, hi, count, cost, collapsed).
    Treelets of k subtrees, of small_k under nodes of fewer than small_below primitives
    (bvhcl.treelet's)."""

    def __init__(self, raw, leaf_lo, leaf_hi, ct, ci, leaf_size, max_leaf,
                 k=treelet.TREELET_LEAVES, small_k=treelet.SMALL_LEAVES,
                 small_below=treelet.SMALL_BELOW):
        self.raw = [tuple(int(v) for v in r) for r in raw]
        self.ct, self.ci, self.ls, self.ms, self.k = ct, ci, leaf_size, max_leaf, k
        self.small_k, self.small_below = small_k, small_below
        self.node = {}
        for i, (x, y) in enumerate(self.raw):
            if x & RAW_LEAF:
                lo, hi = leaf_lo[i], leaf_hi[i]
                self.node[i] = (lo, hi, y, ci * y * _area(lo, hi), True)

    def combine(self, a, b):
        lo = np.minimum(a[0], b[0])
        hi = np.maximum(a[1], b[1])
        n = a[2] + b[2]
        area = _area(lo, hi)
        inner = self.ct * area + a[3] + b[3]
        leaf = self.ci * n * area
        collapsed = a[4] and b[4] and (n <= self.ls or (n <= self.ms and leaf <= inner))
        return lo, hi, n, leaf if collapsed else inner, collapsed

    def run(self):
        order, stack = [], [0]
        while stack:
            x = stack.pop()
            order.append(x)
            if not self.raw[x][0] & RAW_LEAF:
                stack += list(self.raw[x])
        for p in reversed(order):
            if self.raw[p][0] & RAW_LEAF:
                continue
            old = self.combine(*(self.node[c] for c in self.raw[p]))
            if old[4] or not self.restructure(p, old):       # collapsed: left as it is
                self.node[p] = old
        root = self.node[0]
        return root[3] / _area(root[0], root[1])

    def restructure(self, p, old):
        leaves, inner = list(self.raw[p]), [p]
        cap = self.small_k if old[2] < self.small_below else self.k
        while len(leaves) < cap:
            cand = [(j, _area(*self.node[v][:2])) for j, v in enumerate(leaves)
                    if not self.raw[v][0] & RAW_LEAF]
            if not cand:
                break
            j = max(cand, key=lambda t: (t[1], -t[0]))[0]     # largest area, first index
            v = leaves[j]
            inner.append(v)
            leaves[j], right = self.raw[v]
            leaves.append(right)
        nl = len(leaves)
        if nl < 3:
            return False
        full = (1 << nl) - 1
        cost, split = {}, {}
        for s in range(1, full + 1):
            members = [self.node[leaves[j]] for j in range(nl) if s >> j & 1]
            if len(members) == 1:
                cost[s] = members[0][3]
                continue
            low = s & -s
            rest = s ^ low
            best, q = np.inf, 0
            while True:
                best = min(best, cost[low | q] + cost[rest ^ q])
                q = (q - rest) & rest
                if q == rest:
                    break
            lo = np.min([m[0] for m in members], 0)
            hi = np.max([m[1] for m in members], 0)
            n = sum(m[2] for m in members)
            area = _area(lo, hi)
            inner_cost, leaf_cost = self.ct * area + best, self.ci * n * area
            cost[s] = leaf_cost if n <= self.ms and (n <= self.ls or leaf_cost <= inner_cost) \
                else inner_cost
            split[s] = best
        if not cost[full] < old[3]:
            return False
        new_raw, slots = {}, iter(inner)

        def place(s):
            if s & (s - 1) == 0:
                return leaves[s.bit_length() - 1]
            low = s & -s
            rest = s ^ low
            q = 0
            while cost[low | q] + cost[rest ^ q] != split[s]:
                q = (q - rest) & rest
            slot = next(slots)
            new_raw[slot] = (place(low | q), place(rest ^ q))
            return slot

        place(full)
        new_node = {}

        def value(x):
            if x in new_raw:
                new_node[x] = self.combine(value(new_raw[x][0]), value(new_raw[x][1]))
                return new_node[x]
            return self.node[x]

        if not value(p)[3] < old[3]:
            return False
        for x, r in new_raw.items():
            self.raw[x] = r
        self.node.update(new_node)
        return True


@pytest.mark.parametrize("method,scene,policy,costs", [
    ("ploc", "soup", (4, 8), (1.0, 1.0)), ("ploc", "icosphere", (4, 8), (1.0, 1.0)),
    ("ploc", "soup", (1, 1), (1.0, 1.0)), ("ploc", "soup", (2, 6), (1.5, 0.8)),
    ("lbvh", "soup", (4, 8), (1.0, 1.0)), ("lbvh", "icosphere", (2, 6), (1.5, 0.8)),
])
def test_pass_matches_numpy_model(device, method, scene, policy, costs):
    """One round over the builder's raw tree gives the tree's SAH the float64 model
    computes from the same raw tree (near-ties may resolve differently in float32:
    1e-4)."""
    mesh = scenes.random_soup(2000, seed=7) if scene == "soup" else scenes.icosphere(3)
    pol, cost = LeafPolicy(*policy), CostModel(*costs)
    geom = geometry.upload(device, mesh, Timer())
    tree = BUILDERS[method].build(geom, pol, cost, Timer(), treelet_rounds=0)
    n_raw = tree.n_raw
    raw = device.read(tree.raw, np.uint32, 2 * n_raw).reshape(-1, 2)
    box = device.read(tree.bottom_up.box, np.float32, 8 * n_raw).reshape(-1, 2, 4)
    model = _Model(raw, box[:, 0, :3].astype(np.float64), box[:, 1, :3].astype(np.float64),
                   costs[0], costs[1], *policy)
    want = model.run()
    opts = dict(leaf_size=policy[0], max_leaf_size=policy[1], traversal_cost=costs[0],
                intersection_cost=costs[1])
    plain = bvhcl.build(mesh, method=method, treelet_rounds=0, **opts)
    got = bvhcl.build(mesh, method=method, treelet_rounds=1, **opts)
    assert got.stats()["sah"] == pytest.approx(want, rel=1e-4)
    assert got.stats()["sah"] < plain.stats()["sah"] * 0.995     # it does something here
    check_build(got, mesh, n_random=500, camera=8)


@pytest.mark.parametrize("method", ["ploc", "lbvh"])
@pytest.mark.parametrize("scene", ["identical", "flat", "offset", "nested", "default", "tiny",
                                   "slivers"])
def test_rounds_never_raise_sah(method, scene):
    """Stress scenes: each round keeps or lowers the SAH, and every tree traces as
    Embree does."""
    mesh = {"identical": lambda: scenes.identical(3000),
            "flat": lambda: scenes.grid(24, 24),
            "offset": lambda: scenes.offset(scenes.icosphere(3), 1e6),
            "nested": lambda: nested_triangles(300, 1.05),
            "default": scenes.default_scene,
            "tiny": lambda: _scaled(scenes.icosphere(3), 1e-6),
            "slivers": lambda: _slivers(2000)}[scene]()
    last = np.inf
    for rounds in range(treelet.ROUNDS_MAX + 1):
        with warnings.catch_warnings():
            warnings.simplefilter("error")        # no depth fallback
            bvh = bvhcl.build(mesh, method=method, treelet_rounds=rounds)
        sah = bvh.stats()["sah"]
        assert sah <= last * (1 + 1e-6), rounds
        last = sah
        check_build(bvh, mesh, n_random=300, camera=8)


def _scaled(mesh, k):
    return bvhcl.Mesh(mesh.vertices * k, mesh.faces)


def _slivers(n):
    rng = np.random.default_rng(3)
    a = rng.random((n, 3))
    d = rng.normal(size=(n, 3))
    tri = np.stack([a, a + d, a + d * (1 + 1e-4) + 1e-5], axis=1)
    return bvhcl.Mesh.from_triangles(tri)


def _random_raw_tree(n, rng):
    """A raw tree of n leaves at [n - 1, 2n - 1) (as PLOC's and LBVH's), inner nodes
    n - 2 .. 0 made by merging random pairs, root 0."""
    raw = np.zeros((2 * n - 1, 2), np.uint32)
    raw[n - 1:, 0] = RAW_LEAF | np.arange(n, dtype=np.uint32)
    raw[n - 1:, 1] = 1
    live = list(range(n - 1, 2 * n - 1))
    for node in range(n - 2, -1, -1):
        a = live.pop(int(rng.integers(len(live))))
        b = live.pop(int(rng.integers(len(live))))
        raw[node] = (a, b)
        live.append(node)
    return raw


def _root_sah(dev, bu):
    root = dev.read(bu.box, np.float32, 8).reshape(2, 4).astype(np.float64)
    return root[0, 3] / _area(root[0, :3], root[1, :3])


def _leaves_under_root(raw):
    seen, stack = [], [0]
    while stack:
        x = stack.pop()
        if raw[x, 0] & RAW_LEAF:
            seen.append(int(raw[x, 0] & ~np.uint32(RAW_LEAF)))
        else:
            stack += [int(raw[x, 0]), int(raw[x, 1])]
    return sorted(seen)


@pytest.mark.parametrize("policy,costs", [((1, 8), (1.0, 1.0)), ((2, 8), (1.0, 1.0)),
                                          ((2, 6), (1.5, 0.8)), ((4, 8), (1.0, 1.0))])
def test_pass_on_random_trees(device, policy, costs):
    """Random raw trees over random boxes, the pass run directly: the SAH never rises,
    round after round; every leaf stays under the root exactly once; the pass leaves
    exactly the bottom-up results raw_bottom_up computes over the new raw tree; one
    round gives the float64 model's SAH. Also the 4-leaf tree where restructuring a node
    that combine collapses raised the root's cost by 4% (leaf_size 1), before the
    gate."""
    rng = np.random.default_rng(11)
    rule = collapse_rule(LeafPolicy(*policy), CostModel(*costs), True, 1.0)
    cases = []
    for n in (300, 2000):
        lo = rng.random((n, 3)).astype(np.float32)
        hi = lo + (rng.random((n, 3)) ** 3 * 0.3).astype(np.float32)
        cases.append((_random_raw_tree(n, rng), lo, hi))
    lo = np.array([[.003, .024, .026], [.018, .020, .017], [.030, .027, .016], [.042, .032, .008]],
                  np.float32)
    hi = np.array([[.932, .164, .627], [.727, .962, .998], [.619, .963, .106], [1.036, .773, .985]],
                  np.float32)
    raw4 = np.array([[1, 6], [2, 5], [3, 4]] + [[RAW_LEAF | k, 1] for k in range(4)], np.uint32)
    cases.append((raw4, lo, hi))
    for raw, lo, hi in cases:
        n_raw, n = len(raw), len(lo)
        boxes = np.zeros((n, 2, 4), np.float32)
        boxes[:, 0, :3], boxes[:, 1, :3] = lo, hi
        raw_buf, boxes_buf = device.to_device(raw), device.to_device(boxes)
        bu = raw_bottom_up(device, raw_buf, n_raw, None, boxes_buf, True, rule)
        last = _root_sah(device, bu)
        if n <= 300:
            node_lo, node_hi = np.zeros((n_raw, 3)), np.zeros((n_raw, 3))
            node_lo[n - 1:], node_hi[n - 1:] = lo, hi       # raw leaf n - 1 + k: box k
            # the kernels' costs: divided by the larger (CostModel.device_costs)
            model = _Model(raw, node_lo, node_hi, *CostModel(*costs).device_costs, *policy)
            want = model.run()
        for rounds in (1, 2):
            treelet.restructure(device, raw_buf, n_raw, n - 1, n_raw, bu, rule, 1, Timer())
            sah = _root_sah(device, bu)
            assert sah <= last, (n, rounds, sah, last)       # exactly: costs are monotone
            if rounds == 1 and n > 4:
                assert sah < last * 0.99, (n, sah, last)      # and it does something
            if rounds == 1 and n <= 300:
                assert sah == pytest.approx(want, rel=1e-4), n
            last = sah
            new_raw = device.read(raw_buf, np.uint32, 2 * n_raw).reshape(-1, 2)
            assert _leaves_under_root(new_raw) == list(range(n))
            ref = raw_bottom_up(device, raw_buf, n_raw, None, boxes_buf, True, rule)
            for name, got, want_buf, k in (("box", bu.box, ref.box, 8), ("meta", bu.meta, ref.meta, 2)):
                g = device.read(got, np.uint32, k * n_raw)
                w = device.read(want_buf, np.uint32, k * n_raw)
                assert (g == w).all(), (n, rounds, name)


@pytest.mark.parametrize("method", ["ploc", "lbvh"])
@pytest.mark.parametrize("bad", [-1, treelet.ROUNDS_MAX + 1, 1.5, True, "1"])
def test_bad_rounds(method, bad):
    with pytest.raises(ValueError, match="treelet_rounds"):
        bvhcl.build(scenes.icosphere(1), method=method, treelet_rounds=bad)



def test_too_deep_after_treelets_builds_again_without(monkeypatch):
    """A tree the treelet pass leaves deeper than traversal goes is built again by the
    same builder without the pass (here with a lowered limit: 600 nested triangles give
    PLOC depth 13 without treelets, 27 with one round)."""
    from bvhcl import traverse
    mesh = nested_triangles(600, 1.02)
    assert bvhcl.build(mesh, method="ploc").depth > 20
    monkeypatch.setattr(traverse, "MAX_DEPTH", 20)
    with pytest.warns(RuntimeWarning, match="after the treelet pass exceeds .* treelet_rounds=0"):
        bvh = bvhcl.build(mesh, method="ploc")
    assert bvh.method == "ploc" and bvh.options["treelet_rounds"] == 0 and bvh.depth <= 20
    bvh.validate()
