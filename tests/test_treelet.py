"""Treelet restructuring (bvhcl/treelet.py, kernels/treelet.cl), PLOC's default last
pass and LBVH's option: the split table, a numpy model of the pass (the same treelets,
the same optimal arrangement, the same acceptance rule) on both builders' raw trees, the pass never raising the
SAH, round after round, on the stress scenes, and its option's errors. Bit-identical
results on both PoCL devices: test_device.py; its bottom-up results against
finalize's, on both hand-off paths: test_lbvh_ploc.py."""
import warnings

import numpy as np
import pytest

import bvhcl
from bvhcl import geometry, scenes, treelet
from bvhcl.builders import BUILDERS, LeafPolicy
from bvhcl.cost import CostModel
from bvhcl.device import Timer

from helpers import check_build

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
    d = np.maximum(hi - lo, 0.0)
    return 2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0])


class _Model:
    """The pass in float64 over a raw tree: node -> (lo, hi, count, cost, collapsed)."""

    def __init__(self, raw, leaf_lo, leaf_hi, ct, ci, leaf_size, max_leaf, k=7):
        self.raw = [tuple(int(v) for v in r) for r in raw]
        self.ct, self.ci, self.ls, self.ms, self.k = ct, ci, leaf_size, max_leaf, k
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
            if not (old[2] > self.ls and self.restructure(p, old)):
                self.node[p] = old
        root = self.node[0]
        return root[3] / _area(root[0], root[1])

    def restructure(self, p, old):
        leaves, inner = list(self.raw[p]), [p]
        while len(leaves) < self.k:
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


def _nested_triangles(n, ratio):
    s = ratio ** np.arange(n)
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    tri = base[None] * s[:, None, None] + np.array([0, 0, 1e-3]) * np.arange(n)[:, None, None]
    return bvhcl.Mesh.from_triangles(tri)


@pytest.mark.parametrize("method", ["ploc", "lbvh"])
@pytest.mark.parametrize("scene", ["identical", "flat", "offset", "nested", "default", "tiny",
                                   "slivers"])
def test_rounds_never_raise_sah(method, scene):
    """Stress scenes: each round keeps or lowers the SAH, and every tree traces as
    Embree does."""
    mesh = {"identical": lambda: scenes.identical(3000),
            "flat": lambda: scenes.grid(24, 24),
            "offset": lambda: scenes.offset(scenes.icosphere(3), 1e6),
            "nested": lambda: _nested_triangles(300, 1.05),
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


@pytest.mark.parametrize("method", ["ploc", "lbvh"])
@pytest.mark.parametrize("bad", [-1, treelet.ROUNDS_MAX + 1, 1.5, True, "1"])
def test_bad_rounds(method, bad):
    with pytest.raises(ValueError, match="treelet_rounds"):
        bvhcl.build(scenes.icosphere(1), method=method, treelet_rounds=bad)

