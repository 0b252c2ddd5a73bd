"""method="auto": the builder (and its options) for a scene size and a quality goal.

The table follows the build-time/SAH curves measured on icospheres of 80 to 1.3M
triangles and the shared meshes (bench: `python bench/bench_skip.py`, and the full
suite's Pareto plot): below ~1k triangles binned SAH builds faster than LBVH (fewer
launches) and better; from there up LBVH is the fastest build; binned SAH is within ~1%
of sweep SAH's cost at a fraction of its time; sweep SAH (the exact reference) costs
~1.5-4x binned SAH's time, acceptable up to ~300k triangles. PLOC is left out: on these
curves binned SAH builds faster with lower SAH at every size (it wins only on a few
architectural scenes' SAH, which the scene size cannot tell)."""
from __future__ import annotations

QUALITIES = ("fast", "balanced", "high")
SMALL = 1024           # at most this many triangles: binned SAH is the fastest build too
HIGH_MAX = 300_000     # above this, sweep SAH's build time is no longer worth ~1% of SAH

# quality -> [(max triangles, method)], first row whose bound holds
TABLE = {
    "fast": [(SMALL, "binned_sah"), (None, "lbvh")],
    "balanced": [(None, "binned_sah")],
    "high": [(HIGH_MAX, "sweep_sah"), (None, "binned_sah")],
}


def choose(n_prims: int, quality: str = "balanced") -> str:
    if quality not in TABLE:
        raise ValueError(f"quality: expected one of {', '.join(QUALITIES)}, got {quality!r}")
    for bound, method in TABLE[quality]:
        if bound is None or n_prims <= bound:
            return method
    raise AssertionError("unreachable: every row list ends with an open bound")
