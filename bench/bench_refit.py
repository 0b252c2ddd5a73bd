"""Refit benchmark. Writes bench/results/refit.md and bench/results/refit_sah.png.

1. Refit against rebuild, per registered builder, on icosphere(8) (--quick:
   icosphere(7)) deformed: full refit, partial refit (1% of the faces), an empty
   `changed`, each as a fraction of that builder's rebuild; embreex's build of the same
   frame measured in the same run for scale. Partial refits: 1% of the faces in one
   region, and 1% scattered at random. Target: full refit <= 1/10 of an LBVH
   rebuild.
2. The animations (cloth, twist, explosion; 60 frames each) under DynamicBVH's three
   policies (always refit, always rebuild, the default "auto"), tracing R camera rays
   per frame (R = 1M; --quick: 65k). Per frame: update seconds (refit or rebuild),
   trace seconds, SAH. The three policies run interleaved frame by frame, so machine
   load hits them alike. Target: auto's total (update + trace) within 5% of the best.

    python bench/bench_refit.py [--quick] [--method lbvh]

Times are wall-clock seconds through the public API (compile excluded by warm-ups);
part 1 reports medians of several runs."""
from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bvhcl  # noqa: E402
from bvhcl import animation, rays, scenes  # noqa: E402
from bvhcl.dynamic import default_method  # noqa: E402
from bvhcl.reference import EmbreeReference  # noqa: E402
from bvhcl.refit import changed_faces  # noqa: E402

RESULTS = ROOT / "bench" / "results"
BUILDERS_MARK = "### Refit vs rebuild"
ANIM_MARK = "### Animations"
POLICIES = ("refit", "rebuild", "auto")


def timed(fn, reps):
    fn()                                   # warm-up (compiles, caches)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def deform(mesh):
    v = mesh.vertices.astype(np.float64)
    return (v * [1.3, 0.8, 1.0] + 0.05 * np.sin(6 * v[:, [1, 2, 0]])).astype(np.float32)


# The refit's memory floor: one work-item per 8-triangle block reads that block's faces
# and a proportional share of the vertices, and writes the block's 288 bytes of
# triangles and its share of the nodes, all in order. The same bytes a full refit moves,
# with none of its random access or arithmetic: no refit can be faster on the device.
STREAM_SRC = r"""
#ifdef NONTEMPORAL
#define STORE(v, p) __builtin_nontemporal_store((v), (p))
#else
#define STORE(v, p) (*(p) = (v))
#endif
kernel void stream(global const uint *faces, global const float *verts, uint F, uint V,
                   uint n_nodes, global float8 *tri8, global float8 *nodes)
{
    uint b = get_global_id(0), nb = (F + 7) / 8;
    if (b >= nb) return;
    float8 acc = (float8)(0.0f);
    for (uint j = 0; j < 24; ++j) acc.s0 += as_float(faces[min(24 * b + j, 3 * F - 1)]);
    uint v0 = (uint)(((ulong)b * V) / nb), v1 = (uint)(((ulong)(b + 1) * V) / nb);
    for (uint j = 3 * v0; j < 3 * v1; ++j) acc.s1 += verts[j];
    for (uint q = 0; q < 9; ++q) STORE(acc + (float)q, tri8 + 9 * b + q);
    uint n0 = (uint)(((ulong)b * n_nodes) / nb), n1 = (uint)(((ulong)(b + 1) * n_nodes) / nb);
    for (uint k = n0; k < n1; ++k) STORE(acc, nodes + k);
}
"""


def memory_floor(bvh, vertices, reps=9):
    """Device seconds (median) of STREAM_SRC on bvh's device for bvh's sizes, plain and
    with non-temporal stores (None where the compiler lacks them), and the bytes."""
    import pyopencl as cl
    from bvhcl.device import Timer
    from bvhcl.geometry import tri8_bytes
    dev, _ = bvh._device_buffers()
    F, V, n = bvh.mesh.n_faces, len(vertices), bvh.n_nodes
    faces = dev.to_device(np.ascontiguousarray(bvh.mesh.faces, np.uint32))
    verts = dev.to_device(np.ascontiguousarray(vertices, np.float32))
    tri8, nodes = dev.empty(tri8_bytes(F)), dev.empty(32 * n)
    out = {}
    for name, opts in (("plain", []), ("nontemporal", ["-DNONTEMPORAL"])):
        try:
            k = cl.Program(dev.context, STREAM_SRC).build(options=opts).stream
        except cl.Error:
            out[name] = None
            continue
        ts = []
        for _ in range(reps + 1):
            timer = Timer()
            dev.run(k, (F + 7) // 8, faces, verts, F, V, n, tri8, nodes, timer=timer, stage="s")
            ts.append(timer.seconds()["s"])
        out[name] = statistics.median(ts[1:])
    out["written"] = tri8_bytes(F) + 32 * n
    out["read"] = 12 * F + 12 * V
    return out


def part_refit_vs_rebuild(quick):
    sub = 7 if quick else 8
    mesh = scenes.icosphere(sub)
    v = deform(mesh)
    v_alt = (0.999 * v).astype(np.float32)
    moved = bvhcl.Mesh(v, mesh.faces)
    rng = np.random.default_rng(0)
    scattered = np.sort(rng.choice(mesh.n_faces, mesh.n_faces // 100, replace=False))
    cz = mesh.triangles()[:, :, 2].mean(axis=1)
    region = np.flatnonzero(cz > np.quantile(cz, 0.99))     # a cap: 1% of faces, together

    def moved_only(faces):          # positions where only these faces' vertices moved
        vv = mesh.vertices.copy()
        used = np.unique(mesh.faces[faces])
        vv[used] = v[used]
        return vv, changed_faces(mesh, vv)
    v_region, region = moved_only(region)
    v_scat, scattered = moved_only(scattered)
    emb = EmbreeReference(moved)
    rows = []
    for method in bvhcl.methods():
        reps = 3
        t_build = timed(lambda: bvhcl.build(moved, method=method), reps)
        bvh = bvhcl.build(mesh, method=method)
        dev_build = bvh.timings.get("total", float("nan"))
        flip = {"k": 0}

        def full_refit():            # alternate two poses: an identical frame is skipped
            flip["k"] ^= 1
            bvh.refit(v if flip["k"] else v_alt)
        t_refit = timed(full_refit, 7)
        dev_s = sum(x for k, x in bvh._refit_state.last_seconds.items() if k != "wall")
        bvh.refit(mesh.vertices)            # partial refits start from the rest pose
        t_part = timed(lambda: bvh.refit(v_region, changed=region), 7)
        bvh.refit(mesh.vertices)
        t_scat = timed(lambda: bvh.refit(v_scat, changed=scattered), 5)
        t_empty = timed(lambda: bvh.refit(v_scat, changed=[]), 50)
        bvh.validate()                      # the partial refits left a valid tree
        rows.append((method, t_build, t_refit, dev_s, t_part, t_empty, dev_build, t_scat))
        if method == "lbvh":
            floor = memory_floor(bvh, v)
            floor.update(rebuild=t_build, refit_device=dev_s)
        print(f"  {method:11s} build {t_build*1e3:8.1f} ms  refit {t_refit*1e3:6.1f} ms "
              f"({t_refit/t_build:.3f})  partial {t_part*1e3:6.1f} / {t_scat*1e3:6.1f} ms  empty {t_empty*1e6:5.1f} us",
              flush=True)
    head = (f"### Refit vs rebuild: icosphere({sub}), {mesh.n_faces:,} triangles, deformed\n\n"
            f"embreex build of the same frame (same run): {emb.build_seconds*1e3:.0f} ms "
            f"(+{emb.copy_seconds*1e3:.0f} ms mesh copy-in).\n\n"
            "Wall-clock medians through the public API; in brackets the device-profiled kernel "
            "time of the refit and of one build, and their ratio.\n\n"
            "Partial: `changed=` 1% of the faces, either one region (a cap of the sphere: the "
            "usual case, a moving limb) or scattered at random (worst case: every such face "
            "is its own cache miss, and ~10% of the nodes are ancestors).\n\n"
            "| builder | rebuild ms (device) | full refit ms (device) | refit / rebuild (device) | "
            "partial 1% region ms | region / rebuild | partial 1% scattered ms | "
            "empty `changed` µs | full refit / embreex build |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    body = "".join(f"| {m} | {b*1e3:.1f} ({db*1e3:.1f}) | {r*1e3:.1f} ({d*1e3:.1f}) | {r/b:.3f} "
                   f"({d/db:.3f}) | {p*1e3:.1f} | {p/b:.3f} | {sc*1e3:.1f} | {e*1e6:.1f} | "
                   f"{r/emb.build_seconds:.2f} |\n"
                   for m, b, r, d, p, e, db, sc in rows)
    lb = [r for r in rows if r[0] == "lbvh"]
    if lb:
        ratio = lb[0][2] / lb[0][1]
        verdict = (f"\nTarget refit <= 1/10 of an LBVH rebuild: refit/rebuild = {ratio:.3f} "
                   f"({'met' if ratio <= 0.1 else 'NOT met'}).\n" + floor_note(floor))
    else:
        verdict = "\nlbvh is not registered: no LBVH target check.\n"
    return head + body + verdict


def floor_note(f):
    nt = f["nontemporal"]
    nt_s = (f"{nt*1e3:.1f} ms with non-temporal stores ({nt / f['rebuild']:.3f} of the "
            f"rebuild)" if nt is not None else "non-temporal stores not available here")
    return (f"\nMemory floor (`memory_floor`): a kernel that only streams the bytes a full "
            f"refit moves ({f['written']/1e6:.1f} MB written: leaf-ordered triangles and "
            f"nodes; {f['read']/1e6:.1f} MB read: faces and vertices), in order, takes "
            f"{f['plain']*1e3:.1f} ms on the device ({f['plain'] / f['rebuild']:.3f} of the "
            f"LBVH rebuild's wall time), {nt_s}; the LBVH refit's kernels took "
            f"{f['refit_device']*1e3:.1f} ms ({f['refit_device'] / f['plain']:.2f}x the floor).\n")


def part_animations(quick, method):
    side = 256 if quick else 1000
    R = side * side
    out = {}
    for anim in animation.all_animations():
        dyns = {p: bvhcl.DynamicBVH(anim.mesh, method=method, policy=p, rays_per_frame=R)
                for p in POLICIES}
        per = {p: {"update": [], "trace": [], "sah": [], "action": []} for p in POLICIES}
        emb_t = []
        o, d = rays.camera_rays(anim.mesh, 64, 64)
        for dyn in dyns.values():           # compile the uv=False trace before timing
            dyn.intersect(o, d, uv=False)
        for k in range(anim.n_frames):
            v = anim.frame(k)
            mesh_k = bvhcl.Mesh(v, anim.mesh.faces)
            o, d = rays.camera_rays(mesh_k, side, side)
            for p in (POLICIES if k % 2 else POLICIES[::-1]):      # alternate who goes first
                dyn = dyns[p]
                t0 = time.perf_counter()
                if k:
                    dyn.update(v)
                t1 = time.perf_counter()
                dyn.intersect(o, d, uv=False)
                t2 = time.perf_counter()
                dyn.record_trace(t2 - t1, R)
                rec = per[p]
                rec["update"].append(t1 - t0 if k else 0.0)
                rec["trace"].append(t2 - t1)
                rec["sah"].append(dyn.stats()["sah"])
                rec["action"].append(dyn.history[-1]["action"] if k else "build")
            if k % 10 == 0:
                emb = EmbreeReference(mesh_k)
                n = min(R, 250_000)
                t0 = time.perf_counter()
                emb.intersect(o[:n], d[:n])
                emb_t.append((time.perf_counter() - t0) * R / n)
        out[anim.name] = (anim, per, dyns, emb_t, R)
        tot = {p: sum(per[p]["update"]) + sum(per[p]["trace"]) for p in POLICIES}
        print(f"  {anim.name:10s} " + "  ".join(f"{p} {tot[p]:.2f}s" for p in POLICIES) +
              f"  auto: {dyns['auto'].rebuilds} rebuilds", flush=True)
    return out


def animation_tables(results, method, quick):
    R = next(iter(results.values()))[4]
    md = [f"### Animations: DynamicBVH({method!r}), {R:,} camera rays per frame, 60 frames\n",
          "Totals over the 60 frames (frame 0 is the first build, not counted in update). "
          "`auto` is the default policy; `vs best` is its total over the lowest of the three.\n",
          "| animation | triangles | policy | rebuilds | update s | trace s | total s | "
          "mean SAH | vs best |", "|---|---|---|---|---|---|---|---|---|"]
    verdicts = []
    for name, (anim, per, dyns, emb_t, _) in results.items():
        tot = {p: sum(per[p]["update"]) + sum(per[p]["trace"]) for p in POLICIES}
        best = min(tot.values())
        for p in POLICIES:
            kept = f" ({dyns[p].kept} kept the refit)" if dyns[p].kept else ""
            md.append(f"| {name} | {anim.mesh.n_faces:,} | {p} | {dyns[p].rebuilds}{kept} | "
                      f"{sum(per[p]['update']):.2f} | {sum(per[p]['trace']):.2f} | {tot[p]:.2f} | "
                      f"{np.mean(per[p]['sah']):.2f} | {tot[p] / best:.3f} |")
        ok = tot["auto"] <= 1.05 * best
        verdicts.append(f"- {name}: auto {tot['auto']:.2f} s, best {best:.2f} s "
                        f"({min(tot, key=tot.get)}): {'within 5%' if ok else 'NOT within 5%'}; "
                        f"embreex (1 thread) would trace these rays in "
                        f"~{np.mean(emb_t) * anim.n_frames:.1f} s.")
    md.append("")
    md += verdicts
    md.append("\n### Per frame (every 5th): SAH, update ms, trace ms; R = rebuilt that frame, "
              "K = built but kept the refitted tree (lower SAH)\n")
    for name, (anim, per, dyns, _, _) in results.items():
        md.append(f"**{name}**\n")
        md.append("| frame | " + " | ".join(f"{p} SAH | {p} upd ms | {p} trace ms" for p in POLICIES) + " |")
        md.append("|---" * (1 + 3 * len(POLICIES)) + "|")
        for k in list(range(0, anim.n_frames, 5)) + [anim.n_frames - 1]:
            cells = []
            for p in POLICIES:
                mark = {"rebuild": " R", "kept": " K"}.get(per[p]["action"][k], "")
                cells += [f"{per[p]['sah'][k]:.2f}{mark}", f"{per[p]['update'][k]*1e3:.1f}",
                          f"{per[p]['trace'][k]*1e3:.0f}"]
            md.append(f"| {k} | " + " | ".join(cells) + " |")
        acts = "".join({"rebuild": "R", "kept": "K"}.get(a, ".") for a in per["auto"]["action"][1:])
        md.append(f"\nauto's frames 1-59 (R rebuild, K built but kept the refitted tree, "
                  f". refit): `{acts}`\n")
    return "\n".join(md) + "\n"


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4))
    for ax, (name, (anim, per, dyns, _, _)) in zip(np.atleast_1d(axes), results.items()):
        for p, style in zip(POLICIES, ("-", "--", "-")):
            ax.plot(range(anim.n_frames), per[p]["sah"], style, label=f"always {p}" if p != "auto" else "auto (default)")
        rb = [k for k, a in enumerate(per["auto"]["action"]) if a == "rebuild"]
        ax.plot(rb, [per["auto"]["sah"][k] for k in rb], "k.", ms=4, label="auto rebuilds")
        ax.set_title(f"{name} ({anim.mesh.n_faces:,} triangles)")
        ax.set_xlabel("frame")
        ax.set_ylabel("SAH cost (normalised by root area)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="icosphere(7), 65k rays per frame")
    ap.add_argument("--method", default=None, help="builder for the animations (default: "
                    "DynamicBVH's default, the fastest-building registered one)")
    ap.add_argument("--skip-builders", action="store_true",
                    help="only the animations (keeps the builder table of the last run)")
    ap.add_argument("--skip-animations", action="store_true",
                    help="only the builder table (keeps the animations of the last run)")
    args = ap.parse_args()
    method = args.method or default_method()
    RESULTS.mkdir(parents=True, exist_ok=True)
    dev = bvhcl.get_device()
    md = [f"## Refit and dynamic policies ({'quick' if args.quick else 'full'} run)\n",
          f"Device: {dev.name}. Command: `python bench/bench_refit.py"
          f"{' --quick' if args.quick else ''}`. Registered builders: {', '.join(bvhcl.methods())}.\n"]
    out = RESULTS / "refit.md"
    prev = out.read_text() if out.is_file() else ""
    # a partial run keeps the other part of the last run's report
    builders_md = prev[prev.index(BUILDERS_MARK):prev.index(ANIM_MARK) if ANIM_MARK in prev
                       else len(prev)] if BUILDERS_MARK in prev else ""
    anim_md = prev[prev.index(ANIM_MARK):] if ANIM_MARK in prev else ""
    if not args.skip_builders:
        print("refit vs rebuild", flush=True)
        builders_md = part_refit_vs_rebuild(args.quick) + "\n"
        out.write_text("\n".join(md + [builders_md, anim_md]))   # written as soon as known
    if not args.skip_animations:
        print(f"animations ({method})", flush=True)
        res = part_animations(args.quick, method)
        plot(res, RESULTS / "refit_sah.png")
        anim_md = animation_tables(res, method, args.quick) + "\n![per-frame SAH](refit_sah.png)\n"
        out.write_text("\n".join(md + [builders_md, anim_md]))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
