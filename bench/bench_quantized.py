"""Experiment (issue #6's stretch): BVH8 nodes with 8-bit quantised child boxes, 128 bytes
a node instead of 256, traced against the uncompressed layout on the same tree and rays.

    .venv/bin/python bench/bench_quantized.py [--meshes a,b] [--runs N] [--out FILE]

Not part of the library: the measured layout did not pay on this CPU (table in
bench/results/quantized.md), so it lives here as the measurement that says so.

Node (128 B): float4 origin p (lowest child corner), float4 scale s (per axis, a power of
two >= extent / 255), then uchar8 rows qlo_x qlo_y qlo_z qhi_x qhi_y qhi_z, uint8 child,
uchar8 count. A child's box is p + q * s, rounded outwards when quantised (checked in
float32 as the kernel computes it: every dequantised box contains the exact one) and
empty slots get qlo = 255, qhi = 0 (an inverted box no ray enters). The kernel is
kernels/traverse_wide.cl (its walk: wide_walk.h) with its node reads replaced (patched
here at run time, so it follows every change to the real kernel): a slab plane is
(q * s + (p - o)) * inv.
Both layouts are timed interleaved run by run (kernel time, median of --runs).
"""
from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys

import numpy as np
import pyopencl as cl

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bvhcl  # noqa: E402
from bvhcl import rays, scenes  # noqa: E402
from bvhcl.device import load_source  # noqa: E402
from bvhcl.traverse import Hits, query_defines, ray_buffers, read_results, result_buffers  # noqa: E402
from bvhcl.wide import INVALID, stack_size  # noqa: E402

MESH_DIR = pathlib.Path(os.environ.get("BVHCL_MESHES", ROOT.parent / "shared" / "meshes"))
NODE_BYTES = 128


def quantize(nodes) -> tuple[np.ndarray, int]:
    """(n, 128) uint8 nodes from a BVH8's nodes (bvhcl.wide_dtype(8)), and how many
    child boxes the float32 dequantisation would not contain (0 expected)."""
    lo = np.stack([nodes["lo_x"], nodes["lo_y"], nodes["lo_z"]], -1).astype(np.float64)
    hi = np.stack([nodes["hi_x"], nodes["hi_y"], nodes["hi_z"]], -1).astype(np.float64)
    child, count = nodes["child"], nodes["count"]
    valid = ~((child == INVALID) & (count == 0))
    low = np.where(valid[..., None], lo, np.inf).min(1)
    p = np.where(np.isfinite(low), low, 0).astype(np.float32)
    top = np.where(valid[..., None], hi, -np.inf).max(1)
    ext = np.maximum(np.where(np.isfinite(top), top - p, 0), 1e-30)
    s = (2.0 ** np.ceil(np.log2(ext / 255.0))).astype(np.float32)
    qlo = np.floor((lo - p[:, None]) / s[:, None])
    qhi = np.ceil((hi - p[:, None]) / s[:, None])

    def dequant(q):
        return q.astype(np.float32) * s[:, None] + p[:, None]
    for _ in range(3):          # outwards until float32 dequantisation contains the box
        qlo -= valid[..., None] & (dequant(qlo) > lo)
        qhi += valid[..., None] & (dequant(qhi) < hi)
    qlo, qhi = np.clip(qlo, 0, 255), np.clip(qhi, 0, 255)
    misses = int((valid[..., None] & ((dequant(qlo) > lo) | (dequant(qhi) < hi))).sum())
    qlo = np.where(valid[..., None], qlo, 255).astype(np.uint8)
    qhi = np.where(valid[..., None], qhi, 0).astype(np.uint8)
    out = np.zeros((len(nodes), NODE_BYTES), np.uint8)
    head = np.zeros((len(nodes), 8), np.float32)
    head[:, :3], head[:, 4:7] = p, s
    out[:, :32] = head.view(np.uint8)
    for r, q in enumerate([qlo[..., 0], qlo[..., 1], qlo[..., 2],
                           qhi[..., 0], qhi[..., 1], qhi[..., 2]]):
        out[:, 32 + 8 * r:40 + 8 * r] = q
    out[:, 80:112] = np.ascontiguousarray(child, np.uint32).view(np.uint8)
    if count.max(initial=0) > 255:
        raise ValueError("leaf counts above 255 do not fit the uchar count row")
    out[:, 112:120] = count.astype(np.uint8)
    return out, misses


def _patch(src: str) -> str:
    """traverse_wide.cl reading 128-byte quantised nodes (WIDTH 8)."""
    subs = [
        ("""        global const floatW *p = wnodes + (size_t)node * 8;
        global const uint *pc = (global const uint *)(p + 6);""",
         """        global const uchar *qb = (global const uchar *)wnodes + (size_t)node * 128;
        float4 qp = ((global const float4 *)qb)[0], qs = ((global const float4 *)qb)[1];
        global const ulong *qq = (global const ulong *)(qb + 32);
        global const uint *pc = (global const uint *)(qb + 80);
        global const uchar *pcount = qb + 112;
        floatW dox = (floatW)(qp.x - ray->org.x), doy = (floatW)(qp.y - ray->org.y);
        floatW doz = (floatW)(qp.z - ray->org.z);
        floatW qsx = (floatW)(qs.x), qsy = (floatW)(qs.y), qsz = (floatW)(qs.z);
#define QROW(r, sc, dd) (convert_float8(as_uchar8(qq[r])) * sc + dd)"""),
        ("(p[nx] - ox) * ix", "QROW(nx, qsx, dox) * ix"),
        ("(p[ny] - oy) * iy", "QROW(ny, qsy, doy) * iy"),
        ("(p[nz] - oz) * iz", "QROW(nz, qsz, doz) * iz"),
        ("(p[fx] - ox) * ix", "QROW(fx, qsx, dox) * ix"),
        ("(p[fy] - oy) * iy", "QROW(fy, qsy, doy) * iy"),
        ("(p[fz] - oz) * iz", "QROW(fz, qsz, doz) * iz"),
        ("""        uintW child = ((global const uintW *)(p + 6))[0];
        uintW count = ((global const uintW *)(p + 6))[1];""",
         """        uintW child = ((global const uintW *)(qb + 80))[0];
        uintW count = convert_uint8(as_uchar8(((global const ulong *)(qb + 112))[0]));"""),
        ("pc[WIDTH + j]", "(uint)pcount[j]"),
    ]
    for old, new in subs:
        if old not in src:
            raise RuntimeError(f"traverse_wide.cl changed: cannot patch {old.strip()[:60]!r}")
        src = src.replace(old, new)
    return src


def trace(dev, kernel, nodes_buf, n_nodes, tri8_buf, prims_buf, o, d, tri_scale=1.0):
    ob, db, _, _ = ray_buffers(dev, o, d, None, None)
    out = result_buffers(dev, len(o), True)
    ev = dev.run(kernel, len(o), nodes_buf, n_nodes, tri8_buf, float(tri_scale), prims_buf, ob,
                 db, len(o), None, None, 0.0, float(np.inf), *out[1], local=64)
    hits = Hits(*read_results(dev, out, len(o), "quantised traversal", o, d))
    return hits, (ev.profile.end - ev.profile.start) * 1e-9


def bench_mesh(name, runs):
    mesh = scenes.icosphere(8) if name == "icosphere8" else bvhcl.Mesh.load(MESH_DIR / f"{name}.ply")
    wide = bvhcl.build(mesh).collapse(8)
    dev, (nodes_buf, tri8_buf, prims_buf) = wide._device_buffers()
    q, misses = quantize(wide.nodes)
    q_buf = dev.to_device(q)
    defines = query_defines(False, True, True, wide.tri_scale, WIDTH=8,
                            STACK_SIZE=stack_size(8, wide.depth))
    k_plain = dev.kernels("traverse_wide.cl", **defines)["trace_wide"]
    prog = cl.Program(dev.context, _patch(load_source("traverse_wide.cl")))
    k_quant = prog.build(options=dev.build_options(defines)).trace_wide
    ray_sets = {"camera": rays.camera_rays(mesh, 512, 512),
                "random": rays.random_rays(mesh, 262144, seed=7)}
    rows = []
    for kind, (o, d) in ray_sets.items():
        times = {"plain": [], "quant": []}
        hits = {}
        for r in range(runs + 1):
            for key, k, buf in (("plain", k_plain, nodes_buf), ("quant", k_quant, q_buf)):
                h, sec = trace(dev, k, buf, wide.n_nodes, tri8_buf, prims_buf, o, d,
                               wide.tri_scale)
                hits[key] = h
                if r:
                    times[key].append(sec)
        a, b = hits["plain"], hits["quant"]
        same = float(np.mean((a.prim == b.prim) & ((a.t == b.t) | (a.prim < 0))))
        tp, tq = statistics.median(times["plain"]), statistics.median(times["quant"])
        rows.append(f"| {name} | {mesh.n_faces:,} | {kind} | {wide.nodes.nbytes / mesh.n_faces:.1f} "
                    f"| {q.nbytes / mesh.n_faces:.1f} | {len(o) / tp / 1e6:.2f} | {len(o) / tq / 1e6:.2f} "
                    f"| {tp / tq:.3f} | {a.steps[:, 0].mean():.2f} | {b.steps[:, 0].mean():.2f} "
                    f"| {same:.5f} | {misses} |")
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", default="icosphere8,crytek_sponza,stanford_dragon_100k,turbine_blade")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "quantized.md"))
    args = ap.parse_args(argv)
    head = ["# Quantised BVH8 nodes (bench/bench_quantized.py)", "",
            f"Device: {bvhcl.get_device().name}. Binned SAH, SAH collapse to BVH8; kernel "
            f"Mrays/s (medians of {args.runs}, the two layouts interleaved), counting steps; "
            "camera 512x512, random 262144 rays. Bytes a triangle: the nodes only (both "
            "layouts share the 36 B/triangle blocks). `same hits`: fraction of rays with the "
            "same primitive and t. `uncontained`: child boxes the dequantisation would shrink.",
            "",
            "| mesh | triangles | rays | node B/tri 256-B layout | node B/tri 128-B | Mrays/s 256-B "
            "| Mrays/s 128-B | speed ratio (128/256) | nodes/ray 256-B | nodes/ray 128-B "
            "| same hits | uncontained |",
            "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    rows = []
    for name in args.meshes.split(","):
        rows += bench_mesh(name.strip(), args.runs)
    text = "\n".join(head + rows) + "\n"
    pathlib.Path(args.out).write_text(text)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
