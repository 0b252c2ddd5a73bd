"""LBVH and PLOC benchmarks, Embree measured in the same run.

1. LBVH build of icosphere(8) (1.31M triangles) against Embree's build, per stage
   (bounds = centroids, morton, sort, hierarchy = the triangles gathered into Morton
   order with their boxes and one bottom-up walk building the hierarchy with its bounds
   and SAH collapse, finalize = layout), for morton_bits 30 and 63.
2. For every mesh in ../shared/meshes (or BVHCL_MESHES): SAH of LBVH (also with one
   treelet round, treelet_rounds=1) and PLOC relative
   to the best SAH builder registered (sweep_sah, else binned_sah, else midpoint), PLOC's
   also without its treelet pass (treelet_rounds=0) and without that and its sweep SAH
   top (merges only, builders/ploc.py SAH_TOP), build times as ratios to Embree's build
   (PLOC's with and without treelets), and camera-ray Mrays/s of PLOC's tree against
   binned SAH's.
3. SAH with morton_bits 30 against 63 on the largest meshes.
4. PLOC radius 4, 8, 16, 32: build time against SAH ratio (bench/results/ploc_radius.png).

Build times are medians of --runs builds after a warm-up build (compile excluded):
"wall" is BVH.timings["wall"] (host time of the whole build minus compiles), "device"
the sum of profiled kernel times. Writes bench/results/lbvh_ploc.md.

    python bench/bench_lbvh_ploc.py [--quick] [--runs 5]"""
from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np

import bvhcl
from bvhcl import rays, scenes
from bvhcl.builders import ploc
from bvhcl.reference import EmbreeReference

HERE = pathlib.Path(__file__).resolve().parent
MESH_DIR = pathlib.Path(os.environ.get("BVHCL_MESHES", HERE.parents[1] / "shared" / "meshes"))
STAGES = ("bounds", "morton", "sort", "hierarchy", "ploc", "treelet", "finalize")
LBVH_STAGES = ("bounds", "morton", "sort", "hierarchy", "finalize")


def time_build(mesh, method, runs, **opts):
    """(median wall s, median device s, median per-stage s, last BVH)."""
    bvhcl.build(mesh, method=method, **opts)                 # warm-up: compiles
    walls, devs, stages, bvh = [], [], {}, None
    for _ in range(runs):
        bvh = bvhcl.build(mesh, method=method, **opts)
        walls.append(bvh.timings["wall"])
        devs.append(bvh.timings["total"])
        for s in STAGES:
            if s in bvh.timings:
                stages.setdefault(s, []).append(bvh.timings[s])
    return (float(np.median(walls)), float(np.median(devs)),
            {s: float(np.median(v)) for s, v in stages.items()}, bvh)


def embree_build(mesh, runs):
    return float(np.median([EmbreeReference(mesh).build_seconds for _ in range(runs)]))


def camera_mrays(trees, mesh, size=384, runs=5):
    """Camera-ray Mrays/s of each tree and its mean nodes visited per ray; the trees'
    runs interleaved so that the machine's drift hits them alike (a few ms each: at
    192x192 rays and 3 runs the noise exceeded the differences)."""
    o, d = rays.camera_rays(mesh, size, size)
    steps = [float(np.asarray(b.intersect(o, d, return_steps=True).steps)
                   .reshape(len(o), -1)[:, 0].mean()) for b in trees]   # also warms up
    ts = [[] for _ in trees]
    for _ in range(runs):
        for b, t in zip(trees, ts):
            t0 = time.perf_counter()
            b.intersect(o, d)
            t.append(time.perf_counter() - t0)
    return [(len(o) / float(np.median(t)) * 1e-6, s) for t, s in zip(ts, steps)]


def ref_method():
    for m in ("sweep_sah", "binned_sah", "midpoint"):
        if m in bvhcl.methods():
            return m


def meshes(quick):
    paths = sorted(p for p in MESH_DIR.glob("*") if p.suffix in (".ply", ".obj", ".stl"))
    out = []
    for p in paths:
        m = bvhcl.Mesh.load(p)
        out.append((p.stem, m))
    out.sort(key=lambda x: x[1].n_faces)
    if quick:
        out = [x for x in out if x[1].n_faces <= 60_000][:4]
    return out


def section_lbvh(runs, emb_runs, lines):
    mesh = scenes.icosphere(8)
    emb = embree_build(mesh, emb_runs)
    lines += ["## LBVH build, icosphere(8): %d triangles" % mesh.n_faces, "",
              f"Embree build (median of {emb_runs}): **{emb * 1e3:.0f} ms**; target: LBVH "
              f"<= 1/8 of it ({emb / 8 * 1e3:.0f} ms).", "",
              "| morton_bits | " + " | ".join(s for s in LBVH_STAGES) +
              " | device total | wall | wall / Embree | SAH |",
              "|---:|" + "---:|" * (len(LBVH_STAGES) + 4)]
    for bits in (30, 63):
        wall, dev, st, bvh = time_build(mesh, "lbvh", runs, morton_bits=bits)
        row = " | ".join(f"{st.get(s, 0) * 1e3:.1f}" for s in LBVH_STAGES)
        lines.append(f"| {bits} | {row} | {dev * 1e3:.1f} | {wall * 1e3:.1f} | "
                     f"{wall / emb:.3f} (1/{emb / wall:.1f}) | {bvh.stats()['sah']:.2f} |")
        print(lines[-1], flush=True)
    lines += ["", "Stage times in ms (device profiling); `bounds` is the triangles' centroids "
              "plus their bounds' reduction, `hierarchy` the triangles gathered into Morton "
              "order (the leaf order) with their boxes, and the one bottom-up walk that "
              "builds the tree with its bounds and SAH collapse, `finalize` the canonical "
              "layout.", ""]


def ploc_merges_only_sah(mesh) -> float:
    """PLOC's SAH without its sweep SAH top (builders/ploc.py SAH_TOP) and treelet pass:
    merges only."""
    saved = ploc.SAH_TOP
    ploc.SAH_TOP = False
    try:
        return bvhcl.build(mesh, method="ploc", treelet_rounds=0).stats()["sah"]
    finally:
        ploc.SAH_TOP = saved


def section_meshes(mesh_list, runs, emb_runs, lines):
    ref = ref_method()
    have_binned = "binned_sah" in bvhcl.methods()
    lines += [f"## Quality and build time per mesh (SAH relative to `{ref}`)", "",
              f"| mesh | triangles | SAH {ref} | LBVH SAH ratio | LBVH + treelets | PLOC SAH ratio | "
              "PLOC, no treelets | PLOC, merges only | "
              + ("binned SAH ratio | " if have_binned else "") +
              "Embree build ms | LBVH ms (/Embree) | LBVH + treelets ms (/Embree) | "
              "PLOC ms (/Embree) | PLOC treelet stage ms (/Embree) | "
              "PLOC no treelets ms (/Embree) | "
              "PLOC Mrays/s (nodes/ray) | " + ("binned Mrays/s (nodes/ray) |" if have_binned else ""),
              "|---|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if have_binned else "") +
              "---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if have_binned else "")]
    ratios = {"lbvh": [], "lbvh_treelets": [], "ploc": [], "ploc_no_treelets": [],
              "ploc_merges": [], "binned": [], "lbvh_t": [], "lbvh_treelets_t": [],
              "ploc_t": [], "ploc_treelet_stage_t": [], "ploc_no_treelets_t": []}
    for name, mesh in mesh_list:
        emb = embree_build(mesh, emb_runs)
        ref_sah = bvhcl.build(mesh, method=ref).stats()["sah"]
        lw, _, _, lb = time_build(mesh, "lbvh", runs)
        ltw, _, _, ltb = time_build(mesh, "lbvh", runs, treelet_rounds=1)
        pw, _, pst, pb = time_build(mesh, "ploc", runs)
        ptr = pst.get("treelet", 0.0)
        p0w, _, _, p0b = time_build(mesh, "ploc", runs, treelet_rounds=0)
        lr, pr = lb.stats()["sah"] / ref_sah, pb.stats()["sah"] / ref_sah
        p0r = p0b.stats()["sah"] / ref_sah
        ltr = ltb.stats()["sah"] / ref_sah
        ratios["lbvh"].append(lr)
        ratios["lbvh_treelets"].append(ltr)
        ratios["lbvh_treelets_t"].append(ltw / emb)
        ratios["ploc"].append(pr)
        ratios["ploc_no_treelets"].append(p0r)
        ratios["lbvh_t"].append(lw / emb)
        ratios["ploc_t"].append(pw / emb)
        ratios["ploc_treelet_stage_t"].append(max(ptr, 1e-9) / emb)
        ratios["ploc_no_treelets_t"].append(p0w / emb)
        ratios["ploc_merges"].append(ploc_merges_only_sah(mesh) / ref_sah)
        cells = [name, f"{mesh.n_faces:,}", f"{ref_sah:.2f}", f"{lr:.3f}", f"{ltr:.3f}", f"{pr:.3f}",
                 f"{p0r:.3f}", f"{ratios['ploc_merges'][-1]:.3f}"]
        if have_binned:
            bb = bvhcl.build(mesh, method="binned_sah")
            ratios["binned"].append(bb.stats()["sah"] / ref_sah)
            cells.append(f"{ratios['binned'][-1]:.3f}")
        cells += [f"{emb * 1e3:.1f}", f"{lw * 1e3:.1f} ({lw / emb:.2f})",
                  f"{ltw * 1e3:.1f} ({ltw / emb:.2f})",
                  f"{pw * 1e3:.1f} ({pw / emb:.2f})", f"{ptr * 1e3:.1f} ({ptr / emb:.2f})",
                  f"{p0w * 1e3:.1f} ({p0w / emb:.2f})"]
        cells += [f"{mr:.2f} ({st:.1f})" for mr, st in
                  camera_mrays([pb, bb] if have_binned else [pb], mesh)]
        lines.append("| " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    g = {k: float(np.exp(np.mean(np.log(v)))) for k, v in ratios.items() if v}
    lines += ["", "Geometric means: " + ", ".join(f"{k} {v:.3f}" for k, v in g.items()) +
              " (`_t`: build time / Embree build). Mrays/s: 384x384 camera rays, closest hit, "
              "this device, median of 5 runs interleaved between the two trees; in brackets "
              "the mean nodes visited per ray.", ""]


def section_bits(mesh_list, lines):
    """SAH with 30- and 63-bit Morton codes (the morton_bits default's evidence)."""
    lines += ["## morton_bits: SAH with 30 vs 63 bits", "",
              "| mesh | LBVH 30 | LBVH 63 | PLOC 30 | PLOC 63 |", "|---|---:|---:|---:|---:|"]
    for name, mesh in mesh_list:
        sah = [bvhcl.build(mesh, method=m, morton_bits=b).stats()["sah"]
               for m in ("lbvh", "ploc") for b in (30, 63)]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in sah) + " |")
        print(lines[-1], flush=True)
    lines.append("")


def section_radius(mesh_list, runs, lines, png):
    ref = ref_method()
    radii = (4, 8, 16, 32)
    lines += [f"## PLOC radius: build time against SAH (relative to `{ref}`)", "",
              "| mesh | " + " | ".join(f"r={r} ms / SAH ratio" for r in radii) + " |",
              "|---|" + "---:|" * len(radii)]
    pts = {}
    for name, mesh in mesh_list:
        ref_sah = bvhcl.build(mesh, method=ref).stats()["sah"]
        row = []
        for r in radii:
            wall, _, _, b = time_build(mesh, "ploc", runs, radius=r)
            s = b.stats()["sah"] / ref_sah
            pts.setdefault(name, []).append((wall * 1e3, s))
            row.append(f"{wall * 1e3:.1f} / {s:.3f}")
        lines.append(f"| {name} ({mesh.n_faces:,}) | " + " | ".join(row) + " |")
        print(lines[-1], flush=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, p in pts.items():
        x, y = zip(*p)
        ax.plot(x, y, "o-", label=name)
        for (xi, yi), r in zip(p, radii):
            ax.annotate(f"r={r}", (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("PLOC build time, wall (ms, log scale)")
    ax.set_ylabel(f"SAH cost / SAH of {ref} (ratio)")
    ax.set_title("PLOC: search radius trade-off")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    lines += ["", f"Plot: `{png.name}`.", ""]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 runs, four small meshes")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out", default=str(HERE / "results" / "lbvh_ploc.md"))
    a = ap.parse_args(argv)
    runs = 3 if a.quick else a.runs
    emb_runs = 1 if a.quick else 3
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dev = bvhcl.get_device()
    lines = ["# LBVH and PLOC", "", f"Device: {dev.name}. Medians of {runs} builds after a "
             "warm-up; Embree measured in the same run. Command: `python bench/bench_lbvh_ploc.py"
             + (" --quick" if a.quick else "") + "`.", ""]
    t0 = time.perf_counter()
    section_lbvh(runs, emb_runs, lines)
    ml = meshes(a.quick)
    section_meshes(ml, runs, emb_runs, lines)
    big = [x for x in ml if x[1].n_faces >= 20_000][-5:] or ml[-2:]
    section_bits(big[-2:] if a.quick else big, lines)
    section_radius(big[-2:] if a.quick else big, runs, lines, out.parent / "ploc_radius.png")
    lines.append(f"Total bench time {time.perf_counter() - t0:.0f} s.")
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
