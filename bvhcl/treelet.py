"""Treelet restructuring of a raw binary tree (Karras & Aila 2013), on the device
(kernels/treelet.cl): in one bottom-up walk, every node that the leaf collapse keeps as
an inner node rebuilds the TREELET_LEAVES-subtree treelet under it in its SAH-optimal
arrangement (the leaf collapse included), kept only where it lowers the node's cost.
Collapsed nodes are left as they are (rebuilding one could stop its parent from
collapsing and raise the parent's cost), so a round never raises the tree's SAH, and
the result does not depend on the order the device runs the walks in.

Option treelet_rounds of PLOC (default 1) and LBVH (default 0): both keep the raw
tree's bottom-up results (builders.BottomUp) current as they build, so the pass
rewrites the raw tree and those in place and finalize goes on without a bottom-up pass
of its own (the subtrees no longer cover ranges of the primitive order: finalize's
breadth-first emit lays them out).

TREELET_LEAVES = 7, as Karras & Aila chose; measured on PLOC trees with a C model of
the pass (one round, SAH against sweep_sah): 5 leaves bunny 1.065 -> 1.046,
turbine_blade 1.086 -> 1.057; 6 leaves turbine_blade 1.050; 7 leaves 1.040 and 1.046,
for ~2.4x the work of 6 (the subset split search is ~3^N). Nodes of fewer than
SMALL_BELOW (64) primitives take SMALL_LEAVES (6): most treelets lie low in the tree,
where the seventh subtree gains least (numbers below)."""
from __future__ import annotations

import numpy as np

from .cost import integer_in

TREELET_LEAVES = 7
# ... and 6 under nodes of fewer than 64 primitives: PLOC's treelet stage 0.56-0.73x the
# time, SAH against sweep_sah +0.07-0.24% (bunny 1.0399 -> 1.0415, turbine_blade 1.0459
# -> 1.0483, lucy 1.0242 -> 1.0265, Sponza 0.8336 -> 0.8343; interleaved builds). Also
# measured: 5 below 16 (0.61-0.68x, turbine_blade 1.0491), 6 below 16 / 32 / 128 / 256
# (0.87 / 0.76 / 0.67 / 0.65x on the bunny), a third tier of 5 below 8-16 (no clear gain
# over noise), 6 everywhere (0.65x, turbine_blade 1.0504: past 1.05).
SMALL_LEAVES = 6
SMALL_BELOW = 64
ROUNDS_MAX = 3
# work-items per work-group of the walk: each has ~2-3 KB of private arrays (the
# subsets' costs and areas), and PoCL's work-group function keeps those of all its
# work-items (a 126 KB stack frame at 64); in groups of 8 the walk took 12-18% less on
# Sponza and the bunny (interleaved in one process, trees identical), within noise of
# 64 on turbine_blade and engine_2cylinder
LOCAL = 8


def check_rounds(rounds) -> int:
    return integer_in("treelet_rounds", rounds, 0, ROUNDS_MAX)


def split_table(leaves: int = TREELET_LEAVES):
    """kernels/treelet.cl's split enumeration: for each subset s of `leaves` subtrees
    (a bit mask), its two-way splits (low | q, rest ^ q), low = s's lowest bit, q every
    proper subset of rest = s - low, padded to fours with (0, 0); pairs[first[s]:
    first[s + 1]] (uint8 pairs, uint16 offsets). 966 splits for 7 subtrees."""
    pairs, first = [], [0]
    for s in range(1 << leaves):
        if s & (s - 1):
            low = s & -s
            rest = s ^ low
            q = 0
            while True:
                pairs.append((low | q, rest ^ q))
                q = (q - rest) & rest
                if q == rest:
                    break
            while len(pairs) % 4:
                pairs.append((0, 0))
        first.append(len(pairs))
    return np.array(pairs, np.uint8).reshape(-1), np.array(first, np.uint16)


_TABLES = {}       # device -> (pairs, first) buffers


def restructure(dev, raw, n_raw: int, leaf_begin: int, leaf_end: int, bottom_up, rule,
                rounds: int, timer, stage: str = "treelet"):
    """`rounds` passes over the raw tree (uint2[n_raw], its leaves at raw indices
    [leaf_begin, leaf_end)) and its BottomUp results, in place. rule: builders.
    collapse_rule's tuple."""
    if rounds == 0 or n_raw < 3:
        return
    ks = dev.kernels("treelet.cl", TREELET_LEAVES=TREELET_LEAVES, SMALL_LEAVES=SMALL_LEAVES,
                     SMALL_BELOW=f"{SMALL_BELOW}u")
    raw_parents = dev.kernels("finalize.cl")["raw_parents"]
    if dev not in _TABLES:
        _TABLES[dev] = tuple(dev.to_device(a) for a in split_table())
    pairs, first = _TABLES[dev]
    parent = dev.empty(4 * n_raw)
    for _ in range(rounds):
        # parents again each round: the last one rearranged them
        dev.run(raw_parents, n_raw, raw, n_raw, parent, timer=timer, stage=stage)
        dev.run(ks["treelet_walk"], leaf_end - leaf_begin, raw, leaf_begin, leaf_end, parent,
                dev.zeros(4 * n_raw), bottom_up.box, bottom_up.meta, *rule, pairs, first,
                local=LOCAL, timer=timer, stage=stage)

