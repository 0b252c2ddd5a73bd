"""Benchmark suite: devices x scenes x methods x layouts, with Embree beside every scene.

`python -m bvhcl bench [options]` (or `bench/run.py`, `make bench`) runs the matrix and
writes to --out: results.json / results.csv (one row per device config, scene, method and
layout, plus one `embree` row per config and scene), summary.md and PNG plots.

Why subprocesses: PoCL reads POCL_DEVICES and POCL_MAX_PTHREAD_COUNT once, when the
OpenCL platform is first opened, so each (device, thread count) setting runs in its own
worker process (`python -m bvhcl.bench --worker JOB.json`). The worker measures Embree
in the same process, on the same scene and the same rays, so every ratio compares
figures taken side by side. Workers append rows to a JSON-lines file per scene, so a
crash in one config loses at most the scene it was on.

Everything is generic over bvhcl.methods() and, when bvhcl has WideBVH, over the wide
layouts of bvh.collapse(width=W): a newly registered builder shows up here by itself.
"""
from __future__ import annotations

import argparse
import csv
import datetime as _dt
import fnmatch
import json
import math
import os
import pathlib
import platform
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

from .cli import positive_int

SCHEMA = 1
REFERENCE_METHOD = "sweep_sah"       # SAH ratios are taken against this builder's tree
WIDTHS = {"bvh4": 4, "bvh8": 8}

# Procedural scenes: name -> (group, estimated triangles, loader(scenes module)).
PROCEDURAL = {
    **{f"icosphere{k}": ("icosphere", 20 * 4 ** k, (lambda s, k=k: s.icosphere(k)))
       for k in range(5, 10)},
    "soup_10k": ("soup", 10_000, lambda s: s.random_soup(10_000, seed=0)),
    "soup_100k": ("soup", 100_000, lambda s: s.random_soup(100_000, seed=0)),
    "soup_1m": ("soup", 1_000_000, lambda s: s.random_soup(1_000_000, seed=0, size=0.01)),
}

# Presets. `secondary_scenes` is what the device configs after the first one run (the
# first, pthread with every core, runs `scenes`): the full matrix on every config would
# not fit the 30-minute budget on two cores, and thread/device scaling reads well enough
# from a size series plus a few real meshes.
PRESETS = {
    "full": dict(
        scenes="default,meshes,icosphere5,icosphere6,icosphere7,icosphere8,icosphere9,"
               "soup_10k,soup_100k,soup_1m",
        secondary_scenes="default,icosphere5,icosphere6,icosphere7,"
                         "stanford_bunny,stanford_dragon_100k,crytek_sponza",
        rays=65_536, runs=5, trace_runs=3, max_build_s=8.0, budget_min=28.0,
        layouts="binary,bvh4,bvh8"),
    "quick": dict(
        scenes="default,suzanne,icosphere5,soup_10k",
        secondary_scenes="default,icosphere5",
        rays=8_192, runs=5, trace_runs=3, max_build_s=2.0, budget_min=3.0,
        layouts="binary,bvh4,bvh8"),
}
VALIDATE_MAX_TRIS = 2_000_000   # validate() is numpy and costs seconds above this


# --------------------------------------------------------------------------- scenes
def mesh_dir() -> pathlib.Path | None:
    env = os.environ.get("BVHCL_MESHES")
    cands = [pathlib.Path(env)] if env else []
    here = pathlib.Path(__file__).resolve().parent.parent
    cands += [here.parent / "shared" / "meshes", pathlib.Path.cwd().parent / "shared" / "meshes"]
    for c in cands:
        if c.is_dir():
            return c
    return None


def catalogue() -> dict:
    """name -> {group, est (triangles, for ordering), path or None}."""
    cat = {"default": {"group": "default", "est": 20_000, "path": None}}
    d = mesh_dir()
    if d is not None:
        for p in sorted(d.iterdir()):
            if p.suffix.lower() in (".ply", ".obj", ".stl", ".off", ".glb"):
                # ~bytes per triangle across these formats; only orders the scenes
                cat[p.stem] = {"group": "mesh", "est": max(1, p.stat().st_size // 40),
                               "path": str(p)}
    for name, (group, est, _) in PROCEDURAL.items():
        cat[name] = {"group": group, "est": est, "path": None}
    return cat


def select_scenes(spec: str, cat: dict, strict: bool = True) -> list[str]:
    """Comma list of scene names, fnmatch patterns, files, or the groups `meshes`,
    `procedural`, `all`. Ordered by estimated size (smallest first). strict=False (the
    presets) skips names that are not there, such as shared meshes on a machine
    without them, instead of failing."""
    out = []
    for tok in [t.strip() for t in spec.split(",") if t.strip()]:
        if tok == "all":
            names = list(cat)
        elif tok == "meshes":
            names = [n for n, c in cat.items() if c["group"] == "mesh"]
        elif tok == "procedural":
            names = list(PROCEDURAL)
        elif os.path.isfile(tok):
            p = pathlib.Path(tok)
            cat[p.stem] = {"group": "mesh", "est": max(1, p.stat().st_size // 40), "path": str(p)}
            names = [p.stem]
        else:
            names = [n for n in cat if fnmatch.fnmatch(n, tok)]
            if not names and tok not in cat:
                if not strict:
                    print(f"bvhcl bench: scene {tok!r} not available, skipped", file=sys.stderr)
                    continue
                raise ValueError(f"--scenes: {tok!r} matches no scene (have: {', '.join(cat)})")
        out += [n for n in names if n not in out]
    return sorted(out, key=lambda n: cat[n]["est"])


def load_scene(name: str, info: dict):
    from . import scenes
    from .mesh import Mesh
    if name == "default":
        return scenes.default_scene()
    if name in PROCEDURAL:
        return PROCEDURAL[name][2](scenes)
    return Mesh.load(info["path"])


# --------------------------------------------------------------------------- devices
def _child_env(threads=None) -> dict:
    env = dict(os.environ)
    env.setdefault("POCL_DEVICES", "pthread basic")
    # children run `python -m bvhcl.bench`: let them find this bvhcl even uninstalled
    root = str(pathlib.Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    if threads is not None:
        env["POCL_MAX_PTHREAD_COUNT"] = str(threads)
    return env


def list_devices() -> list[dict]:
    """OpenCL devices as a child process sees them (so POCL_DEVICES applies)."""
    r = subprocess.run([sys.executable, "-m", "bvhcl.bench", "--list-devices"],
                       capture_output=True, text=True, env=_child_env(), timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"listing OpenCL devices failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _describe_devices() -> list[dict]:
    import pyopencl as cl
    from .device import devices
    out = []
    for d in devices():
        c = d.cl_device
        out.append({"device": d.name, "platform": c.platform.name.strip(),
                    "name": c.name.strip(), "driver": c.driver_version.strip(),
                    "version": c.version.strip(), "compute_units": int(c.max_compute_units),
                    "cpu": bool(c.type & cl.device_type.CPU), "usable": bool(d.is_cpu),
                    "oclgrind": "oclgrind" in c.platform.name.lower()})
    return out


def _short(dev: dict) -> str:
    n = dev["name"]
    if "portable computing language" in dev["platform"].lower():
        return n.split("-")[0]                       # pthread, basic, ...
    return "".join(ch if ch.isalnum() else "_" for ch in n)[:24].strip("_")


def device_configs(devs: list[dict], device_filter: str | None, threads: list[int]) -> list[dict]:
    """One config per CPU device (Oclgrind, a simulator, is skipped), and one per thread
    count for PoCL's pthread device. The first config is the primary one."""
    wanted = [t.strip().lower() for t in device_filter.split(",")] if device_filter else None
    configs = []
    for dev in devs:
        if not dev["cpu"] or dev["oclgrind"] or not dev["usable"]:
            continue
        if wanted and not any(w in dev["device"].lower() for w in wanted):
            continue
        short = _short(dev)
        if short == "pthread":
            for t in sorted(set(threads), reverse=True):
                configs.append({"label": f"pthread-{t}t", "device": dev["device"], "threads": t})
        else:
            configs.append({"label": short, "device": dev["device"],
                            "threads": 1 if short == "basic" else None})
    if not configs:
        have = "; ".join(d["device"] for d in devs) or "none"
        raise ValueError(f"--devices: no CPU OpenCL device selected (have: {have})")
    return configs


# --------------------------------------------------------------------------- timing helpers
def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _median_time(fn, runs):
    out, ts = None, []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, statistics.median(ts)


def _rate(n, s):
    return n / s / 1e6 if s > 0 else float("nan")


def _ratio(a, b):
    try:
        return a / b if (a is not None and b not in (None, 0) and not math.isnan(b)) else None
    except TypeError:
        return None


class RaySets:
    """The scene's three ray sets, with Embree's answers. Shadow rays start at Embree's
    camera hit points, so every method traces exactly the same shadow rays."""

    def __init__(self, mesh, n, ref, trace_runs):
        from . import rays
        side = max(8, int(round(math.sqrt(n))))
        self.camera = rays.camera_rays(mesh, side, side)
        self.random = rays.random_rays(mesh, n, seed=1)
        want_c, self.emb_camera_s = self.time(lambda: ref.intersect(*self.camera), trace_runs)
        want_r, self.emb_random_s = self.time(lambda: ref.intersect(*self.random), trace_runs)
        so, sd, tmin, tmax = rays.shadow_rays(mesh, want_c.t, *self.camera)
        self.shadow = (so, sd, tmin, tmax)
        want_s, self.emb_shadow_s = self.time(lambda: ref.occluded(*self.shadow), trace_runs)
        self.want = {"camera": want_c, "random": want_r, "shadow": want_s}

    @staticmethod
    def time(fn, runs):
        return _median_time(fn, runs)

    def counts(self):
        return {"camera": len(self.camera[0]), "random": len(self.random[0]),
                "shadow": len(self.shadow[0])}


def _trace(obj, rs: RaySets, runs: int) -> dict:
    """Mrays/s and agreement with Embree for one tree (binary or wide)."""
    from .reference import compare_hits
    out = {}
    o, d = rs.camera
    obj.intersect(o[:64], d[:64])                                   # warm-up (compile)
    so, sd, tmin, tmax = rs.shadow
    if len(so):
        obj.occluded(so[:64], sd[:64], tmin, tmax)
    mism, total, max_rel = 0, 0, 0.0
    for kind in ("camera", "random"):
        hits, s = _median_time(lambda k=kind: obj.intersect(*getattr(rs, k)), runs)
        cmp = compare_hits(hits, rs.want[kind])
        out[f"{kind}_s"] = s
        out[f"{kind}_mismatch"] = cmp["mismatch_fraction"]
        mism += cmp["mismatches"]
        total += cmp["rays"]
        max_rel = max(max_rel, cmp["max_rel_t_error"])
    occ, s = _median_time(lambda: obj.occluded(*rs.shadow), runs)
    bad = int((np.asarray(occ, bool) != rs.want["shadow"]).sum())
    out["shadow_s"] = s
    out["shadow_mismatch"] = bad / len(occ) if len(occ) else 0.0
    mism += bad
    total += len(occ)
    out["mismatches"] = mism
    out["mismatch_fraction"] = mism / total if total else 0.0
    out["max_rel_t_error"] = max_rel
    return out


# --------------------------------------------------------------------------- worker
def _layouts(spec: str) -> list[str]:
    import bvhcl
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n != "binary" and n not in WIDTHS]
    if bad:
        raise ValueError(f"--layouts: unknown {', '.join(bad)} (binary, {', '.join(WIDTHS)})")
    if not hasattr(bvhcl, "WideBVH"):
        names = [n for n in names if n == "binary"]
    return names


def _predicted_build_s(history, method, n):
    """Build seconds on n triangles, extrapolated (n log n) from the largest scene this
    method has built so far in this worker; None without a usable history (none, or one
    too small to say anything: fixed per-level costs dominate tiny scenes, so
    extrapolating from them would overestimate wildly)."""
    h = history.get(method)
    if not h:
        return None
    n0, s0 = h
    if n0 < 10_000 or n > 64 * n0:
        return None
    return s0 * (n / n0) * math.log2(max(n, 2)) / math.log2(max(n0, 2))


def run_worker(job: dict) -> int:
    import bvhcl
    from .reference import EmbreeReference
    from .bvh import InvalidBVH
    try:
        from tqdm import tqdm
    except ImportError:                       # progress bars are optional
        def tqdm(it, **kw):
            return it
    dev = bvhcl.get_device(job["device"])
    cld = dev.cl_device
    base = {"schema": SCHEMA, "config": job["label"], "device": dev.name,
            "driver": cld.driver_version.strip(), "device_version": cld.version.strip(),
            "threads": job["threads"] if job["threads"] is not None else int(cld.max_compute_units),
            "compute_units": int(cld.max_compute_units),
            "pocl_max_pthread_count": os.environ.get("POCL_MAX_PTHREAD_COUNT", "")}
    methods = job["methods"]
    layouts = job["layouts"]
    cat = job["catalogue"]
    history: dict = {}
    out_path = pathlib.Path(job["rows"])
    bar = tqdm(total=len(job["scenes"]) * len(methods), desc=job["label"], unit="build",
               dynamic_ncols=True, leave=True, mininterval=0.5)
    for scene in job["scenes"]:
        rows = []
        info = cat[scene]
        if time.time() > job["deadline"]:
            _append(out_path, [{**base, "scene": scene, "scene_group": info["group"],
                                "method": m, "layout": lay, "error": "",
                                "skipped": "time budget (--budget-min) spent"}
                               for m in methods for lay in layouts])
            bar.update(len(methods))
            continue
        if hasattr(bar, "set_postfix_str"):
            bar.set_postfix_str(f"{scene}: loading")
        try:
            mesh = load_scene(scene, info)
        except Exception as e:                      # a broken file: one error row, go on
            rows.append({**base, "scene": scene, "scene_group": info["group"], "method": "-",
                         "layout": "-", "error": f"load: {type(e).__name__}: {e}"})
            _append(out_path, rows)
            bar.update(len(methods))
            continue
        n = int(mesh.n_faces)
        srow = {**base, "scene": scene, "scene_group": info["group"], "triangles": n}

        # Embree, same process: median of construction times (each constructor commits).
        if hasattr(bar, "set_postfix_str"):
            bar.set_postfix_str(f"{scene} ({n} tris): embree")
        emb_runs = 3 if n < 2_000_000 else 1
        refs = [EmbreeReference(mesh) for _ in range(emb_runs)]
        ref = refs[-1]
        emb_build = statistics.median(r.build_seconds for r in refs)
        emb_copy = statistics.median(r.copy_seconds for r in refs)
        del refs
        rs = RaySets(mesh, job["rays"], ref, job["trace_runs"])
        cnt = rs.counts()
        emb = {"embree_build_s": emb_build, "embree_copy_s": emb_copy,
               "embree_camera_mrays": _rate(cnt["camera"], rs.emb_camera_s),
               "embree_random_mrays": _rate(cnt["random"], rs.emb_random_s),
               "embree_shadow_mrays": _rate(cnt["shadow"], rs.emb_shadow_s),
               "embree_trace_s": rs.emb_camera_s + rs.emb_random_s + rs.emb_shadow_s}
        emb["embree_total_s"] = emb_build + emb["embree_trace_s"]
        rays_info = {f"rays_{k}": v for k, v in cnt.items()}
        rows.append({**srow, **rays_info, **emb, "method": "embree", "layout": "embree",
                     "build_s": emb_build, "build_total_s": emb_build,
                     "camera_mrays": emb["embree_camera_mrays"],
                     "random_mrays": emb["embree_random_mrays"],
                     "shadow_mrays": emb["embree_shadow_mrays"],
                     "trace_s": emb["embree_trace_s"], "total_s": emb["embree_total_s"],
                     "mismatch_fraction": 0.0, "max_rel_t_error": 0.0,
                     "peak_rss_mb": _rss_mb(), "error": ""})

        for method in methods:
            if hasattr(bar, "set_postfix_str"):
                bar.set_postfix_str(f"{scene} ({n} tris): {method}")
            mrow = {**srow, **rays_info, **emb, "method": method}
            pred = _predicted_build_s(history, method, n)
            why = None
            if time.time() > job["deadline"]:
                why = "time budget (--budget-min) spent"
            elif pred is not None and pred > job["max_build_s"]:
                why = f"predicted build {pred:.1f} s > --max-build-s {job['max_build_s']}"
            if why:
                rows += [{**mrow, "layout": lay, "error": "", "skipped": why} for lay in layouts]
                bar.update(1)
                continue
            try:
                rows += _bench_method(mesh, method, layouts, dev, rs, job, mrow, history, InvalidBVH)
            except Exception as e:                  # record, never abort the matrix
                rows.append({**mrow, "layout": "binary", "error": f"{type(e).__name__}: {e}"})
            bar.update(1)
        _fill_sah_ratios(rows)
        _append(out_path, rows)
        del rs, ref, mesh
    bar.close()
    return 0


def _bench_method(mesh, method, layouts, dev, rs, job, mrow, history, InvalidBVH):
    import bvhcl
    n = int(mesh.n_faces)
    t0 = time.perf_counter()
    first = bvhcl.build(mesh, method=method, device=dev)       # warm-up: compiles
    first_s = time.perf_counter() - t0
    compile_s = first.compile_seconds
    valid = ""
    if n <= VALIDATE_MAX_TRIS:
        try:
            first.validate()
            valid = "ok"
        except InvalidBVH as e:
            valid = f"invalid: {e}"
    runs = job["runs"] if first_s - compile_s < 2.0 else max(3, job["runs"] // 2)
    walls, devs, stages, bvh = [], [], {}, first
    for _ in range(runs):
        bvh = bvhcl.build(mesh, method=method, device=dev)
        walls.append(bvh.timings["wall"])
        devs.append(bvh.timings["total"])
        for k, v in bvh.timings.items():
            if k not in ("wall", "total"):
                stages.setdefault(k, []).append(v)
    build_s = statistics.median(walls)
    if n >= history.get(method, (0, 0))[0]:
        history[method] = (n, build_s)          # compile is once per process: left out
    base = {**mrow, "build_s": build_s, "build_device_s": statistics.median(devs),
            "build_runs": runs, "compile_s": compile_s, "first_build_s": first_s,
            **{f"stage_{k}_s": statistics.median(v) for k, v in stages.items()},
            "build_vs_embree": _ratio(build_s, mrow["embree_build_s"])}
    out = []
    for lay in layouts:
        row = dict(base, layout=lay, error="")
        try:
            if lay == "binary":
                obj, collapse_s, lvalid = bvh, 0.0, valid
            else:
                w = WIDTHS[lay]
                bvh.collapse(width=w)                               # warm-up: compiles
                obj, collapse_s = _median_time(lambda: bvh.collapse(width=w), min(runs, 3))
                lvalid = ""
                if n <= VALIDATE_MAX_TRIS:
                    try:
                        obj.validate()
                        lvalid = "ok"
                    except Exception as e:
                        lvalid = f"invalid: {e}"
            row["collapse_s"] = collapse_s
            row["build_total_s"] = build_s + collapse_s
            row["build_vs_embree"] = _ratio(row["build_total_s"], mrow["embree_build_s"])
            row["valid"] = lvalid
            st = obj.stats()
            if "depth_max" not in st:                   # WideBVH.stats says "depth"
                st["depth_max"] = st.get("depth", getattr(obj, "depth", None))
            for k in ("sah", "depth_max", "depth_mean", "nodes", "leaves", "leaf_size_mean",
                      "leaf_size_max", "bytes", "fill_rate"):
                if k in st:
                    row[k] = st[k]
            tr = _trace(obj, rs, job["trace_runs"])
            cnt = rs.counts()
            for kind in ("camera", "random", "shadow"):
                row[f"{kind}_mrays"] = _rate(cnt[kind], tr[f"{kind}_s"])
                row[f"{kind}_vs_embree"] = _ratio(row[f"{kind}_mrays"],
                                                  mrow[f"embree_{kind}_mrays"])
                row[f"{kind}_mismatch"] = tr[f"{kind}_mismatch"]
            row["mismatch_fraction"] = tr["mismatch_fraction"]
            row["mismatches"] = tr["mismatches"]
            row["max_rel_t_error"] = tr["max_rel_t_error"]
            row["trace_s"] = tr["camera_s"] + tr["random_s"] + tr["shadow_s"]
            row["total_s"] = row["build_total_s"] + row["trace_s"]
            row["total_vs_embree"] = _ratio(row["total_s"], mrow["embree_total_s"])
        except Exception as e:
            row["error"] = f"{type(e).__name__}: {e}"
        row["peak_rss_mb"] = _rss_mb()
        out.append(row)
    return out


def _fill_sah_ratios(rows):
    """sah_ratio = SAH / SAH of the reference builder on the same scene and layout; when
    that builder is absent (not registered, skipped, failed) the best SAH among the
    methods stands in, and sah_reference says which."""
    by_layout: dict = {}
    for r in rows:
        if r.get("sah") is not None and r["method"] != "embree":
            by_layout.setdefault(r["layout"], []).append(r)
    for lay, rs in by_layout.items():
        ref = [r for r in rs if r["method"] == REFERENCE_METHOD]
        if ref:
            val, name = ref[0]["sah"], REFERENCE_METHOD
        else:
            val, name = min(r["sah"] for r in rs), "best"
        for r in rs:
            r["sah_ratio"] = r["sah"] / val if val > 0 else None
            r["sah_reference"] = name


def _append(path, rows):
    with open(path, "a") as f:
        for r in rows:
            f.write(json.dumps(r, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


# --------------------------------------------------------------------------- report
def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def _geomean(vals):
    vals = [v for v in vals if v is not None and not (isinstance(v, float) and math.isnan(v)) and v > 0]
    return math.exp(sum(map(math.log, vals)) / len(vals)) if vals else None


def _ok(r):
    return not r.get("error") and not r.get("skipped")


def write_rows(out: pathlib.Path, rows: list[dict], meta: dict):
    with open(out / "results.json", "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1, default=_json_default)
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in keys})


def summary_tables(rows: list[dict], configs: list[str]) -> list[str]:
    """Markdown: per config an aggregate table (geometric means over that config's
    scenes), then the primary config's per-scene rows for the binary layout."""
    lines = []
    for cfg in configs:
        crow = [r for r in rows if r["config"] == cfg]
        if not crow:
            continue
        dev = crow[0]
        scenes = sorted({r["scene"] for r in crow})
        lines += [f"### {cfg}: {dev['device']} (driver {dev['driver']}, {dev['threads']} "
                  f"thread(s)), geometric mean over {len(scenes)} scene(s)", "",
                  "| method | layout | build ms | build / Embree | SAH ratio | camera Mrays/s | "
                  "random Mrays/s | shadow Mrays/s | camera / Embree | random / Embree | "
                  "shadow / Embree | worst mismatch | max rel t err | scenes |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        keys = []
        for r in crow:
            if (r["method"], r["layout"]) not in keys and r["method"] != "-":
                keys.append((r["method"], r["layout"]))
        keys.sort(key=lambda k: (k[0] != "embree", k[0], list(("binary", *WIDTHS)).index(k[1])
                                 if k[1] in ("binary", *WIDTHS) else 0))
        for m, lay in keys:
            g = [r for r in crow if r["method"] == m and r["layout"] == lay and _ok(r)]
            if not g:
                continue
            gm = {k: _geomean([r.get(k) for r in g]) for k in
                  ("build_total_s", "build_vs_embree", "sah_ratio", "camera_mrays", "random_mrays",
                   "shadow_mrays", "camera_vs_embree", "random_vs_embree", "shadow_vs_embree")}
            worst = max((r.get("mismatch_fraction") or 0.0) for r in g)
            terr = max((r.get("max_rel_t_error") or 0.0) for r in g)
            ms = gm["build_total_s"] * 1e3 if gm["build_total_s"] else None
            lines.append(f"| {m} | {lay} | {_fmt(ms)} | {_fmt(gm['build_vs_embree'])} | "
                         f"{_fmt(gm['sah_ratio'], '.3f')} | {_fmt(gm['camera_mrays'])} | "
                         f"{_fmt(gm['random_mrays'])} | {_fmt(gm['shadow_mrays'])} | "
                         f"{_fmt(gm['camera_vs_embree'])} | {_fmt(gm['random_vs_embree'])} | "
                         f"{_fmt(gm['shadow_vs_embree'])} | {_fmt(worst, '.2e') if m != 'embree' else 'truth'} | "
                         f"{_fmt(terr, '.1e') if m != 'embree' else ''} | {len(g)} |")
        lines.append("")
    return lines


def scene_table(rows: list[dict], cfg: str) -> list[str]:
    crow = [r for r in rows if r["config"] == cfg and r["layout"] in ("binary", "embree")]
    lines = [f"### {cfg}: per scene (binary layout)", "",
             "| scene | triangles | method | build ms | compile s | SAH ratio | depth | "
             "camera Mrays/s | random Mrays/s | shadow Mrays/s | mismatch | note |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    seen = []
    for r in crow:
        if r["scene"] not in seen:
            seen.append(r["scene"])
    for s in seen:
        for r in [r for r in crow if r["scene"] == s]:
            note = r.get("error") or r.get("skipped") or ""
            if r.get("valid", "ok") not in ("ok", ""):
                note = (note + " " + r["valid"]).strip()
            ms = r.get("build_s") * 1e3 if r.get("build_s") is not None else None
            lines.append(f"| {s} | {r.get('triangles', '')} | {r['method']} | {_fmt(ms)} | "
                         f"{_fmt(r.get('compile_s'), '.2f')} | {_fmt(r.get('sah_ratio'), '.3f')} | "
                         f"{_fmt(r.get('depth_max'))} | {_fmt(r.get('camera_mrays'))} | "
                         f"{_fmt(r.get('random_mrays'))} | {_fmt(r.get('shadow_mrays'))} | "
                         f"{_fmt(r.get('mismatch_fraction'), '.1e') if r['method'] != 'embree' else ''} | "
                         f"{note[:80].replace('|', '/')} |")
    lines.append("")
    return lines


def write_summary(out: pathlib.Path, rows: list[dict], meta: dict, plots: list[str]):
    configs = meta["configs"]
    lines = ["# bvhcl benchmark", "",
             f"Command: `{meta['command']}`  ", f"Date: {meta['date']}, "
             f"{meta['wall_s']:.0f} s wall. Host: {meta['host']}. bvhcl {meta['bvhcl']}.  ",
             f"Rays per set: {meta['rays']} (camera {meta.get('camera_side', '')}² pinhole, "
             "random origins in the scene box with random directions, shadow rays from "
             "Embree's camera hits to a light). Build: median of "
             f"{meta['runs']} after a warm-up (fewer for multi-second builds; `build_runs` in "
             "the rows), compile time apart. Traces: median of "
             f"{meta['trace_runs']}. Embree (embreex, one thread, one ray at a time) measured "
             "in the same process on the same scene and rays; `/ Embree` columns are build "
             "time ratios (> 1: slower than Embree) and Mrays/s ratios (> 1: faster).", "",
             "Devices: " + "; ".join(f"`{c['label']}` = {c['device']} ({c['threads']} thread(s))"
                                      for c in meta["config_details"]) + ".", ""]
    lines += ["## By method", ""] + summary_tables(rows, configs)
    if configs:
        lines += ["## Per scene", ""] + scene_table(rows, configs[0])
    bad = [r for r in rows if r.get("error")]
    if bad:
        lines += ["## Errors", ""] + [f"- {r['config']} / {r['scene']} / {r['method']} / "
                                      f"{r.get('layout')}: {r['error'][:200]}" for r in bad] + [""]
    if plots:
        lines += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    (out / "summary.md").write_text("\n".join(lines))
    return lines


# --------------------------------------------------------------------------- plots
def make_plots(out: pathlib.Path, rows: list[dict], configs: list[str]) -> list[str]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plots (pip install bvhcl[bench])", file=sys.stderr)
        return []
    if not configs:
        return []
    prim = configs[0]
    good = [r for r in rows if _ok(r) and r.get("method") not in (None, "-")]
    P = [r for r in good if r["config"] == prim]
    methods = sorted({r["method"] for r in P if r["method"] != "embree"})
    cmap = plt.get_cmap("tab10")
    color = {m: cmap(i % 10) for i, m in enumerate(methods)}
    marker = {"binary": "o", "bvh4": "s", "bvh8": "D"}
    written = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(name)

    # 1. build time vs SAH ratio (quality/speed Pareto front), primary config, binary.
    fig, ax = plt.subplots(figsize=(7.5, 5))
    med = []
    for m in methods:
        g = [r for r in P if r["method"] == m and r["layout"] == "binary" and r.get("sah_ratio")
             and r.get("build_vs_embree")]
        if not g:
            continue
        x = [r["build_vs_embree"] for r in g]
        y = [r["sah_ratio"] for r in g]
        ax.scatter(x, y, color=color[m], alpha=0.35, s=18)
        gx, gy = _geomean(x), _geomean(y)
        ax.scatter([gx], [gy], color=color[m], s=110, edgecolor="k", label=f"{m} (geo. mean)", zorder=3)
        med.append((gx, gy))
    front = sorted(p for p in med if not any(q[0] <= p[0] and q[1] <= p[1] and q != p for q in med))
    if len(front) > 1:
        ax.plot(*zip(*front), "k--", lw=1, label="Pareto front")
    ax.axvline(1.0, color="k", lw=1.5, ls=":", label="Embree build time")
    ax.set_xscale("log")
    ref = next((r.get("sah_reference") for r in P if r.get("sah_reference")), REFERENCE_METHOD)
    ax.set_xlabel("build time / Embree build time on the same scene (x, log)")
    ax.set_ylabel(f"SAH cost / SAH of {ref} (same scene)")
    ax.set_title(f"Build speed vs tree quality ({prim}; small dots: scenes)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    save(fig, "pareto_build_vs_sah.png")

    # 2. total time (build + tracing the ray sets) vs error: rays that disagree with
    #    Embree, and the largest relative t error where both hit the same triangle.
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    nr = next((r.get("rays_camera", 0) + r.get("rays_random", 0) + r.get("rays_shadow", 0)
               for r in P if r.get("rays_camera")), 0)
    e = [r for r in P if r["method"] == "embree"]
    for ax, key, ylabel, lin in (
            (axes[0], "mismatch_fraction", "fraction of rays that disagree with Embree (symlog)", 1e-6),
            (axes[1], "max_rel_t_error", "largest relative t error vs Embree (symlog)", 1e-8)):
        for m in methods:
            for lay, mk in marker.items():
                g = [r for r in P if r["method"] == m and r["layout"] == lay and r.get("total_s")]
                if g:
                    ax.scatter([r["total_s"] for r in g], [r.get(key) or 0.0 for r in g],
                               color=color[m], marker=mk, alpha=0.7, s=24, label=f"{m} {lay}")
        if e:
            ax.scatter([r["total_s"] for r in e], [0.0] * len(e), marker="*", s=120, color="k",
                       label="Embree (ground truth)", zorder=3)
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=lin)
        ax.set_ylim(bottom=-lin / 10)
        ax.set_xlabel(f"build + trace time, ~{nr} rays per scene (s, log)")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"Run time vs error ({prim}; one point per scene; rays: camera + random + shadow)")
    save(fig, "time_vs_error.png")

    # 3. build time vs triangle count (log-log), procedural series as lines.
    fig, ax = plt.subplots(figsize=(7.5, 5))
    for m in methods + ["embree"]:
        c = "k" if m == "embree" else color[m]
        g = [r for r in P if r["method"] == m and r["layout"] in ("binary", "embree")
             and r.get("build_s")]
        for grp, ls in (("icosphere", "-"), ("soup", "--")):
            s = sorted((r["triangles"], r["build_s"]) for r in g if r["scene_group"] == grp)
            if s:
                ax.plot(*zip(*s), ls, color=c, marker="o", ms=3,
                        label=f"{m} ({grp})" if m != "embree" else f"Embree ({grp})")
        s = [(r["triangles"], r["build_s"]) for r in g if r["scene_group"] in ("mesh", "default")]
        if s:
            ax.scatter(*zip(*s), color=c, marker="x", s=18, alpha=0.6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("triangles (log)")
    ax.set_ylabel("build time (s, log; compile excluded)")
    ax.set_title(f"Build time scaling ({prim}; x: real meshes)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    save(fig, "build_scaling.png")

    # 4. Mrays/s per method and device config (geometric mean over shared scenes).
    common = None
    for cfg in configs:
        s = {r["scene"] for r in good if r["config"] == cfg}
        common = s if common is None else common & s
    common = common or set()
    keys = []
    for r in good:
        if r["config"] in configs and r["scene"] in common:
            k = "embree" if r["method"] == "embree" else f"{r['method']} {r['layout']}"
            if k not in keys:
                keys.append(k)
    keys.sort(key=lambda k: (k != "embree", k))
    fig, axes = plt.subplots(3, 1, figsize=(max(7.5, 0.55 * len(keys) * max(1, len(configs)) / 2 + 3), 9),
                             sharex=True)
    width = 0.8 / max(1, len(configs))
    for ax, kind in zip(axes, ("camera", "random", "shadow")):
        for j, cfg in enumerate(configs):
            vals = []
            for k in keys:
                g = [r for r in good if r["config"] == cfg and r["scene"] in common and
                     ("embree" if r["method"] == "embree" else f"{r['method']} {r['layout']}") == k]
                vals.append(_geomean([r.get(f"{kind}_mrays") for r in g]) or 0)
            ax.bar(np.arange(len(keys)) + (j - (len(configs) - 1) / 2) * width, vals, width,
                   label=cfg, color=cmap(j % 10))
        ax.set_ylabel(f"{kind} Mrays/s")
        ax.grid(True, axis="y", alpha=0.3)
    if "embree" in keys:
        for ax in axes:
            ax.axvspan(-0.5, 0.5, color="0.85", zorder=-1)
    axes[0].legend(fontsize=8, title="device config")
    axes[0].set_title(f"Trace speed, geo. mean over {len(common)} scene(s) run on every "
                      "config (shaded: Embree)", fontsize=10)
    axes[-1].set_xticks(np.arange(len(keys)))
    axes[-1].set_xticklabels(keys, rotation=35, ha="right", fontsize=8)
    save(fig, "mrays_by_method_device.png")
    return written


# --------------------------------------------------------------------------- driver
def parse_args(argv):
    p = argparse.ArgumentParser(prog="bvhcl bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="small scenes, few rays: a smoke run (< 1 minute)")
    p.add_argument("--scenes", help="comma list: names, fnmatch patterns, files, or groups "
                   "meshes / procedural / all (default: the preset's)")
    p.add_argument("--secondary-scenes", help="scenes for the device configs after the first "
                   "(default: the preset's; 'same' = --scenes)")
    p.add_argument("--methods", help="comma list of builders (default: every registered one)")
    p.add_argument("--layouts", help="comma list of binary, bvh4, bvh8 (default: all there are)")
    p.add_argument("--devices", help="comma list of substrings of device names, e.g. "
                   "pthread,basic (default: every CPU device; Oclgrind never)")
    p.add_argument("--threads", type=_thread_counts, help="PoCL pthread thread counts, comma "
                   "list (default: 1 and every core)")
    p.add_argument("--rays", type=positive_int, help="rays per ray set (default: 65536; quick 8192)")
    p.add_argument("--runs", type=positive_int, help="timed builds per row after the warm-up (default 5)")
    p.add_argument("--trace-runs", type=positive_int, help="timed traces per ray set (default 3)")
    p.add_argument("--max-build-s", type=float, help="skip a method on a scene when its "
                   "extrapolated build time exceeds this (default 8; quick 2)")
    p.add_argument("--budget-min", type=float, help="wall-clock budget in minutes: the first "
                   "config may use 60%% of it, the others share the rest; scenes and methods "
                   "past a config's share are skipped (default 28; quick 3)")
    p.add_argument("--out", default="bench/results", help="output folder (default bench/results)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--report-only", action="store_true",
                   help="redo summary and plots from OUT/results.json, run nothing")
    p.add_argument("--list", action="store_true", help="list scenes, methods, device configs; run nothing")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--list-devices", action="store_true", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def _thread_counts(text: str) -> list:
    """argparse type of --threads: a comma list of integers >= 1."""
    return [positive_int(t.strip()) for t in text.split(",")]


def _report_only(out: pathlib.Path, plots: bool) -> int:
    """--report-only: summary and plots from OUT/results.json; ValueError naming the
    file when it is missing or not what the benchmark writes."""
    path = out / "results.json"
    try:
        data = json.loads(path.read_text())
        return _report(out, list(data["rows"]), dict(data["meta"]), plots)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (run the benchmark first)") from None
    except (ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
        raise ValueError(f"{path}: not a bench results file ({type(e).__name__}: {e})") from None


def main(argv=None) -> int:
    """`bvhcl bench` entry point; argv without the program and subcommand names. Bad
    input: argparse's usage error, or a ValueError (bvhcl.cli reports it in one line)."""
    args = parse_args(sys.argv[1:] if argv is None else list(argv))
    if args.list_devices:
        print(json.dumps(_describe_devices()))
        return 0
    if args.worker:
        with open(args.worker) as f:
            return run_worker(json.load(f))
    out = pathlib.Path(args.out)
    if args.report_only:
        return _report_only(out, not args.no_plots)

    import bvhcl
    preset = dict(PRESETS["quick" if args.quick else "full"])
    for k in ("rays", "runs", "trace_runs", "max_build_s", "budget_min"):
        if getattr(args, k) is not None:
            preset[k] = getattr(args, k)
    all_methods = bvhcl.methods()
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else all_methods
    unknown = [m for m in methods if m not in all_methods]
    if unknown:
        raise ValueError(f"--methods: unknown {', '.join(unknown)} "
                         f"(registered: {', '.join(all_methods)})")
    layouts = _layouts(args.layouts or preset["layouts"])
    cat = catalogue()
    scenes = select_scenes(args.scenes or preset["scenes"], cat, strict=bool(args.scenes))
    sec_spec = args.secondary_scenes or (args.scenes if args.scenes else preset["secondary_scenes"])
    secondary = scenes if sec_spec == "same" else select_scenes(
        sec_spec, cat, strict=bool(args.secondary_scenes))
    secondary = [s for s in secondary if s in cat]
    threads = args.threads or sorted({1, os.cpu_count() or 1})
    configs = device_configs(list_devices(), args.devices, threads)
    if args.list:
        print("scenes:", ", ".join(f"{s} (~{cat[s]['est']})" for s in scenes))
        print("secondary scenes:", ", ".join(secondary))
        print("methods:", ", ".join(methods), "| layouts:", ", ".join(layouts))
        for c in configs:
            print(f"config {c['label']}: {c['device']}, threads {c['threads']}")
        return 0

    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rows_path = out / "rows.jsonl"
    rows_path.unlink(missing_ok=True)
    failures = 0
    budget_s = preset["budget_min"] * 60.0
    for i, c in enumerate(configs):
        left = budget_s - (time.perf_counter() - t_start)
        share = left * (0.6 if i == 0 and len(configs) > 1 else 1.0 / (len(configs) - i))
        job = {"deadline": time.time() + max(share, 0.0),"label": c["label"], "device": c["device"], "threads": c["threads"],
               "scenes": scenes if i == 0 else secondary, "methods": methods,
               "layouts": layouts, "catalogue": cat, "rows": str(rows_path.resolve()),
               **{k: preset[k] for k in ("rays", "runs", "trace_runs", "max_build_s")}}
        job_path = out / f".job-{c['label']}.json"
        job_path.write_text(json.dumps(job))
        print(f"[{i + 1}/{len(configs)}] {c['label']}: {c['device']}, threads={c['threads']}, "
              f"{len(job['scenes'])} scenes x {len(methods)} methods x {len(layouts)} layouts",
              file=sys.stderr, flush=True)
        r = subprocess.run([sys.executable, "-m", "bvhcl.bench", "--worker", str(job_path)],
                           env=_child_env(c["threads"]))
        job_path.unlink(missing_ok=True)
        if r.returncode != 0:
            failures += 1
            print(f"worker {c['label']} exited with {r.returncode}; its finished scenes are kept",
                  file=sys.stderr)
    rows = [json.loads(line) for line in rows_path.read_text().splitlines()] if rows_path.exists() else []
    meta = {"schema": SCHEMA, "command": "bvhcl bench " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": _dt.datetime.now().isoformat(timespec="seconds"),
            "host": f"{platform.node()}, {_cpu_model()}, {os.cpu_count()} cores, "
                    f"Python {platform.python_version()}",
            "bvhcl": bvhcl.__version__, "configs": [c["label"] for c in configs],
            "config_details": configs, "methods": methods, "layouts": layouts,
            "scenes": scenes, "secondary_scenes": secondary,
            "camera_side": max(8, int(round(math.sqrt(preset["rays"])))),
            "wall_s": time.perf_counter() - t_start, **preset}
    rc = _report(out, rows, meta, not args.no_plots)
    rows_path.unlink(missing_ok=True)             # results.json holds every row
    print(f"bench: {len(rows)} rows, {meta['wall_s']:.0f} s; results in {out}/", file=sys.stderr)
    return 1 if failures else rc


def _report(out, rows, meta, plots=True) -> int:
    write_rows(out, rows, meta)
    names = make_plots(out, rows, meta["configs"]) if plots else []
    write_summary(out, rows, meta, names)
    return 0


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


if __name__ == "__main__":
    sys.exit(main())
