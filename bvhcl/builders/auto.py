"""method="auto": the builder(s) for a scene size and a quality goal.

The table follows the build-time/SAH curves measured on icospheres of 80 to 1.3M
triangles (`python bench/bench_auto.py`) and the full suite's per-scene SAH ratios:
below ~1k triangles binned SAH builds faster than LBVH (fewer launches) and better; from
there up LBVH is the fastest build; binned SAH is within ~1% of sweep SAH's cost at a
fraction of its time; sweep SAH (the exact reference) costs ~1.5-4x binned SAH's time,
acceptable up to ~300k triangles.

"high" builds two trees and keeps the one of lower SAH: PLOC (with its treelet pass)
builds faster than sweep SAH and beats its SAH on architectural, CAD and small scenes
(van_gogh_room 0.807, Sponza 0.834, cad_adis16480 0.925 of sweep SAH's cost; icospheres
up to 1,280 triangles), but loses by 1-5% on the larger scanned meshes (bunny 1.042,
turbine_blade 1.048) and on spheres from 5,120 triangles up (builders/ploc.py); the
scene size cannot tell them apart, and either builder alone would be dominated on some
of them. PLOC is never picked alone: above HIGH_MAX binned SAH has the lower SAH on the
icosphere curve (47.40 against 49.08 at 327k) and builds faster, and "high" already
tries PLOC."""
from __future__ import annotations

QUALITIES = ("fast", "balanced", "high")
SMALL = 1024           # at most this many triangles: binned SAH is the fastest build too
HIGH_MAX = 300_000     # above this, sweep SAH's build time is no longer worth ~1% of SAH

# quality -> [(max triangles, candidate methods)], first row whose bound holds; with
# several candidates each builds and the lowest SAH wins
TABLE = {
    "fast": [(SMALL, ("binned_sah",)), (None, ("lbvh",))],
    "balanced": [(None, ("binned_sah",))],
    "high": [(HIGH_MAX, ("sweep_sah", "ploc")), (None, ("binned_sah", "ploc"))],
}


def candidates(n_prims: int, quality: str = "balanced") -> tuple:
    """The builders method="auto" runs for a scene of n_prims triangles."""
    if not isinstance(quality, str) or quality not in TABLE:
        raise ValueError(f"quality: expected one of {', '.join(QUALITIES)}, got {quality!r}")
    for bound, methods in TABLE[quality]:
        if bound is None or n_prims <= bound:
            return methods
    raise AssertionError("unreachable: every row list ends with an open bound")


def describe(n_prims: int, quality: str = "balanced") -> str:
    """candidates() as text: "lbvh", or "sweep_sah+ploc" (best SAH of the two)."""
    return "+".join(candidates(n_prims, quality))
