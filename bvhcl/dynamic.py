"""DynamicBVH: a BVH that follows an animated mesh, refitting each frame and rebuilding
when the tree has degraded enough that a rebuild pays for itself.

Policies
  "refit"    always refit (never rebuild after the first build)
  "rebuild"  always rebuild
  "auto"     (default) rent-or-buy on measured costs. A refitted tree traces slower
             than a fresh one by its degradation D (SAH / SAH of a fresh build of the
             same frame): c * R * S * (1 - 1/D) seconds more per frame for R rays, where
             S is its SAH and c (seconds per ray per unit of SAH) is measured, by a
             probe trace of 16k camera rays after the first build and then from every
             record_trace() the caller makes. D is estimated as 1 + g * (frames since
             the build), the growth g learned at each rebuild: it refits first, then
             builds, and compares the two SAHs (mean of the recent measurements).
             Until the first rebuild D is taken as S / S0 (S0: the SAH when built),
             which also counts what a fresh build would see change (a wave lifting a
             cloth, an explosion spreading out) and so errs either way; to keep g
             current it rebuilds at least every 20 frames. The excess is summed over
             the frames since the last build; once it reaches what a rebuild costs
             beyond a refit (timed on their last runs: the build, plus the set-up of
             the new tree's first refit, minus a steady refit) the next frame rebuilds. For a
             linearly growing excess that rebuild period, sqrt(2 T_rebuild / growth),
             minimises the average frame time, and rent-or-buy never pays more than
             twice the best fixed choice. When a single refit frame already costs more
             than a rebuild (violent motion) it rebuilds every frame, refitting every
             8th frame to re-measure. A rebuild's tree replaces the refitted one only
             when its SAH is lower by more than KEEP_MARGIN; otherwise the new tree is
             dropped (stats()["kept"], history action "kept") and the refitted one goes
             on. Both trees are on the device for that comparison.
"""
from __future__ import annotations

import time

import numpy as np

from . import rays as raysets
from .builders import methods
from .bvh import BVH, build
from .cost import real_number, sah_cost_device
from .device import get_device
from .mesh import as_mesh

POLICIES = ("auto", "refit", "rebuild")
METHOD_PREFERENCE = ("lbvh", "ploc", "binned_sah", "sweep_sah", "midpoint")
PROBE_SIDE = 128          # probe trace: 128 x 128 camera rays
RETRY_EVERY = 8           # while rebuilding every frame, refit every 8th to re-measure
EXPLORE_EVERY = 20        # rebuild (and re-measure the growth) at least every 20 frames
# A rebuild's tree replaces the refitted one only when its SAH is lower by more than
# this: fresh builds' SAH scatters by a percent or two from frame to frame, and a tree
# that has refitted well keeps doing so (an LBVH built on a flat cloth stays within
# 0.4% of a fresh build under 60 frames of waves; trees built on wavy frames lose
# ~0.5% a frame: bench_refit's cloth took 9-12% longer under `auto` than under
# always-refit when every rebuild's tree was taken).
KEEP_MARGIN = 0.02
RAYS_PER_FRAME_MAX = 2 ** 53   # exact as a float: the cost model multiplies by it


def default_method() -> str:
    """The fastest-building registered builder: per-frame rebuilds want cheap builds."""
    have = methods()
    for m in METHOD_PREFERENCE:
        if m in have:
            return m
    return have[0]


def _sah(bvh: BVH) -> float:
    """The tree's SAH, summed where its nodes are (bvhcl.cost.sah_cost_device): after a
    refit they are on the device, and reading them back each frame would cost more
    than the refit (icosphere(8): ~35 ms against ~12)."""
    dev, bufs = bvh._device_buffers()
    return sah_cost_device(dev, bufs[0], bvh.n_nodes, bvh.cost)


class DynamicBVH:
    """A BVH over an animated mesh. update(vertices) moves it to the next frame.

    mesh: the first frame (anything bvhcl.build accepts); later frames keep its faces.
    method (None: default_method(), the fastest-building registered builder) and
    **build_options go to bvhcl.build. policy: "auto" (default), "refit" or "rebuild"
    (see the module doc). rays_per_frame (1_000_000): rays traced per frame, which
    sets how much a degraded tree costs. trace_cost (None: measured): seconds per ray
    per unit of SAH. max_degradation (None: off): also rebuild whenever SAH / SAH at
    build exceeds this."""

    def __init__(self, mesh, method: str | None = None, policy: str = "auto", *,
                 rays_per_frame: int = 1_000_000, trace_cost: float | None = None,
                 max_degradation: float | None = None, device=None, **build_options):
        if policy not in POLICIES:
            raise ValueError(f"policy: expected one of {', '.join(POLICIES)}, got {policy!r}")
        if isinstance(rays_per_frame, (bool, np.bool_)) or \
                not (isinstance(rays_per_frame, (int, np.integer)) and
                     0 <= rays_per_frame <= RAYS_PER_FRAME_MAX):
            raise ValueError("rays_per_frame: expected an integer from 0 to 2**53, got "
                             f"{rays_per_frame!r}")
        if trace_cost is not None:
            trace_cost = real_number("trace_cost", trace_cost)
            if not (np.isfinite(trace_cost) and trace_cost > 0):
                raise ValueError(f"trace_cost: expected a positive number or None, got {trace_cost!r}")
        if max_degradation is not None:
            max_degradation = real_number("max_degradation", max_degradation)
            if not max_degradation >= 1:
                raise ValueError(f"max_degradation: expected a number >= 1 or None, got {max_degradation!r}")
        self.method = method if method is not None else default_method()   # build checks it
        self.policy = policy
        self.rays_per_frame = int(rays_per_frame)
        self.trace_cost = trace_cost
        self.max_degradation = max_degradation
        self.device = get_device(device)
        self.build_options = build_options
        self.refits = 0
        self.rebuilds = 0
        self.kept = 0                      # rebuilds whose tree lost to the refitted one
        self.frames = 0
        self.history: list[dict] = []      # per update: action, seconds (auto: sah, degradation)
        self._excess = 0.0                 # modelled extra trace seconds since the last build
        self._first_excess = None          # excess of the first refit after a build
        self._since_build = 0
        self._eager = 0                    # frames rebuilt in a row on the first-excess rule
        self._refit_seconds = None         # a steady refit (not a new tree's first)
        self._first_refit_seconds = None
        self._growth = None                # learned degradation growth per frame
        self._valence = None               # face corners per vertex (changed= checks)
        self._build(as_mesh(mesh))
        if self.trace_cost is None and policy == "auto" and self.rays_per_frame:
            self._probe()

    # --- measurements ---------------------------------------------------------------
    def _build(self, mesh, rival_sah=None) -> bool:
        """Builds a tree of `mesh`. rival_sah: the SAH of the current tree, refitted to
        the same frame; it stays (and the new tree is dropped) unless the new one's SAH
        is lower by more than KEEP_MARGIN. Returns whether the new tree was kept."""
        old = getattr(self, "bvh", None)
        if old is not None and rival_sah is None:   # its buffers go back to the pool first
            old._release_device_buffers()
        c0 = self.device.compile_seconds
        t0 = time.perf_counter()
        new = build(mesh, method=self.method, device=self.device, **self.build_options)
        # the SAH at build the policy compares against, summed like every later frame's
        # (_sah), so an unmoved tree's ratio is exactly 1
        self._sah0 = _sah(new)
        self._build_seconds = time.perf_counter() - t0 - (self.device.compile_seconds - c0)
        self._excess = 0.0
        self._since_build = 0
        if rival_sah is not None and self._sah0 >= (1.0 - KEEP_MARGIN) * rival_sah:
            new._release_device_buffers(keep_nodes=False)    # never handed out: discarded
            return False
        if old is not None and rival_sah is not None:
            old._release_device_buffers()
        self.bvh = new
        return True

    def _probe(self):
        o, d = raysets.camera_rays(self.bvh.mesh, PROBE_SIDE, PROBE_SIDE)
        self.bvh.intersect(o, d)                       # compile and warm up
        t0 = time.perf_counter()
        self.bvh.intersect(o, d)
        self.record_trace(time.perf_counter() - t0, len(o))

    def record_trace(self, seconds: float, n_rays: int):
        """Reports a trace of n_rays on the current tree that took `seconds`: the auto
        policy's trace cost follows these measurements (running mean of recent ones).
        seconds: a finite number >= 0, n_rays: an integer >= 0 (ValueError otherwise);
        a trace of no rays or no time changes nothing. An inf here once turned the policy's
        extra-cost sum into NaN, and it refitted for good however far the tree degraded."""
        seconds = real_number("seconds", seconds)
        if not (np.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"seconds: expected a finite number >= 0, got {seconds!r}")
        if isinstance(n_rays, (bool, np.bool_)) or \
                not (isinstance(n_rays, (int, np.integer)) and n_rays >= 0):
            raise ValueError(f"n_rays: expected an integer >= 0, got {n_rays!r}")
        s = _sah(self.bvh)
        if n_rays == 0 or s <= 0 or seconds == 0:
            return
        c = seconds / (float(n_rays) * s)
        if np.isfinite(c) and c > 0:
            self.trace_cost = c if self.trace_cost is None else 0.5 * (self.trace_cost + c)

    # --- frames -------------------------------------------------------------------------
    def update(self, vertices, changed=None) -> BVH:
        """Moves to the next frame's vertex positions ((V, 3), the same faces): refits or
        rebuilds per the policy and returns the tree (also self.bvh). changed: as for
        BVH.refit (used when it refits; a face left out whose vertex moved is a
        ValueError whatever the policy does)."""
        t0 = time.perf_counter()
        faces_changed = None
        if changed is not None:                 # checked on every path, used by refits
            from .refit import check_changed
            faces_changed = check_changed(changed, self.bvh.mesh.n_faces)
        # the policy's choice changes its state only once the frame went through (a
        # rejected frame, bad vertices say, left a rebuild marked forced)
        action, forced, eager = self._choose()
        if action == "rebuild":
            from .refit import _vertex_use, _with_vertices, check_vertices, listed_faces
            mesh = self.bvh.mesh
            v32 = check_vertices(mesh, vertices)
            refitted = None
            if faces_changed is not None:   # a refit checks this; a rebuild alone would not
                if self._valence is None:
                    self._valence = _vertex_use(mesh)[0]       # the faces never change
                listed_faces(self._valence, mesh, v32, faces_changed)
            if self.policy == "auto" and self._since_build and not forced:
                # refit first: its SAH against the fresh build's measures the degradation,
                # and the better of the two trees goes on (KEEP_MARGIN)
                self.bvh.refit(v32, changed=changed)
                refitted = (_sah(self.bvh), self._since_build + 1)
            if not self._build(_with_vertices(mesh, v32),
                               rival_sah=refitted[0] if refitted else None):
                # the refitted tree stays, as good as fresh now (excess 0) but not new:
                # its next refit is a steady one, not a new tree's set-up
                action = "kept"
                self.kept += 1
                self._since_build = 1
            self.rebuilds += 1
            if refitted is not None and self._sah0 > 0:
                # unclipped: fresh builds' SAH scatters by a percent or two either way,
                # so clipping each sample at 0 would bias the mean upwards
                g = (refitted[0] / self._sah0 - 1.0) / refitted[1]
                self._growth = g if self._growth is None else 0.5 * (self._growth + g)
        else:
            c0 = self.device.compile_seconds
            r0 = time.perf_counter()
            self.bvh.refit(vertices, changed=changed)
            rt = time.perf_counter() - r0 - (self.device.compile_seconds - c0)
            if self._since_build == 0:       # a new tree's first refit sets up its state
                self._first_refit_seconds = rt
            else:
                self._refit_seconds = rt
            self.refits += 1
            self._since_build += 1
        sah = degradation = None
        if self.policy == "auto":          # fixed policies skip the SAH pass
            sah = _sah(self.bvh)
            degradation = sah / self._sah0 if self._sah0 > 0 else 1.0
        if action == "refit" and sah:
            # before any rebuild has measured the growth, SAH / SAH at build stands in
            # (it also counts changes a fresh build would see, so it over-rebuilds)
            d = degradation if self._growth is None else \
                1.0 + max(self._growth, 0.0) * self._since_build
            excess = (self.trace_cost or 0.0) * self.rays_per_frame * sah * (1.0 - 1.0 / d)
            if not np.isfinite(excess):
                # an overflowing rate: d == 1 made inf * 0 = NaN, which no comparison ever
                # passes (the policy then refitted for good); only a degraded tree adds
                excess = np.inf if d > 1 else 0.0
            self._excess += excess
            if self._since_build == 1:
                self._first_excess = excess
        self._eager = eager
        self.frames += 1
        self.history.append({"action": action, "sah": sah, "degradation": degradation,
                             "seconds": time.perf_counter() - t0})
        return self.bvh

    def _choose(self) -> tuple:
        """(action, forced: a rebuild max_degradation's cap takes without comparing,
        the eager count after this frame)."""
        eager = self._eager
        if self.policy != "auto":
            return self.policy, False, eager
        if self.max_degradation is not None and self._sah0 > 0 and \
                _sah(self.bvh) / self._sah0 > self.max_degradation:
            return "rebuild", True, eager    # the cap: the new tree is taken, not compared
        net = self._rebuild_extra()
        if self._excess >= net:                                    # rent-or-buy: buy
            return "rebuild", False, 0
        if self._growth is not None and self._since_build >= EXPLORE_EVERY:
            return "rebuild", False, eager   # re-measure the growth now and then
        if self._since_build == 0 and self._first_excess is not None and self._first_excess >= net:
            # one refit frame would already cost more than a rebuild: rebuild now, but
            # refit now and then to see whether the motion has calmed down
            eager += 1
            if eager % RETRY_EVERY:
                return "rebuild", False, eager
        return "refit", False, eager

    def _rebuild_extra(self) -> float:
        """Seconds a rebuild costs beyond a refit: the build, plus the set-up the new
        tree's first refit pays, minus the steady refit it replaces (compile excluded;
        never below a quarter of the build, so one odd timing cannot force rebuilds)."""
        b = self._build_seconds
        steady = self._refit_seconds
        if steady is None:
            return b
        first = self._first_refit_seconds or steady
        return max(b + max(first - steady, 0.0) - steady, 0.25 * b)

    # --- queries and stats ------------------------------------------------------------
    def intersect(self, *args, **kwargs):
        return self.bvh.intersect(*args, **kwargs)

    def occluded(self, *args, **kwargs):
        return self.bvh.occluded(*args, **kwargs)

    def stats(self) -> dict:
        """Counters and costs; sah, sah_at_build and degradation are summed on the device
        (_sah), within ~1e-6 of bvh.stats()["sah"], bvh.sah_at_build, bvh.degradation,
        except after a rebuild that kept the refitted tree ("kept"): then sah_at_build is
        that rebuild's SAH, which the policy measures degradation against."""
        sah, s0 = _sah(self.bvh), self._sah0
        return {"method": self.method, "policy": self.policy, "frames": self.frames,
                "refits": self.refits, "rebuilds": self.rebuilds, "kept": self.kept,
                "sah": sah, "sah_at_build": s0,
                "degradation": sah / s0 if s0 > 0 else 1.0, "growth": self._growth,
                "build_seconds": self._build_seconds,
                "refit_seconds": self._refit_seconds, "rebuild_extra_seconds": self._rebuild_extra(),
                "trace_cost": self.trace_cost,
                "rays_per_frame": self.rays_per_frame}

    def __repr__(self):
        return (f"<bvhcl.DynamicBVH {self.method}/{self.policy}: {self.frames} frames, "
                f"{self.refits} refits, {self.rebuilds} rebuilds>")
