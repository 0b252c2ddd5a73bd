"""The benchmark suite: a tiny quick run end to end (subprocess workers per device and
thread count, Embree beside it, JSON/CSV/summary/plots), and its pure helpers."""
import csv
import json
import subprocess
import sys

import pytest

import bvhcl
from bvhcl import bench

ROW_FIELDS = ["config", "device", "driver", "threads", "scene", "triangles", "method", "layout",
              "build_s", "compile_s", "build_runs", "sah", "sah_ratio", "depth_max",
              "leaf_size_mean", "bytes", "peak_rss_mb", "camera_mrays", "random_mrays",
              "shadow_mrays", "camera_vs_embree", "build_vs_embree", "mismatch_fraction",
              "max_rel_t_error", "embree_build_s", "embree_camera_mrays", "total_s"]


def run_bench(*args):
    return subprocess.run([sys.executable, "-m", "bvhcl.bench", *args], capture_output=True,
                          text=True, timeout=240)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    layouts = "binary,bvh4" if hasattr(bvhcl, "WideBVH") else "binary"
    r = run_bench("--quick", "--scenes", "icosphere5", "--methods", "midpoint", "--layouts", layouts,
                  "--rays", "2048", "--runs", "2", "--trace-runs", "1", "--devices", "pthread,basic",
                  "--threads", "1,2", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    return out, json.loads((out / "results.json").read_text()), layouts.split(",")


def test_quick_run_writes_every_output(quick_run):
    out, data, _ = quick_run
    for name in ("results.json", "results.csv", "summary.md", "pareto_build_vs_sah.png",
                 "time_vs_error.png", "build_scaling.png", "mrays_by_method_device.png"):
        assert (out / name).stat().st_size > 0, name
    with open(out / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == len(data["rows"])
    summary = (out / "summary.md").read_text()
    assert "| midpoint | binary |" in summary and "| embree |" in summary


def test_rows_have_the_fields_and_agree_with_embree(quick_run):
    _, data, layouts = quick_run
    rows = data["rows"]
    assert {r["config"] for r in rows} == {"pthread-2t", "pthread-1t", "basic"}
    for cfg in ("pthread-2t", "pthread-1t", "basic"):
        got = {(r["method"], r["layout"]) for r in rows if r["config"] == cfg}
        assert got == {("embree", "embree")} | {("midpoint", lay) for lay in layouts}
    for r in rows:
        assert not r.get("error") and not r.get("skipped"), r
        if r["method"] == "embree":
            assert r["build_s"] > 0 and r["camera_mrays"] > 0
            continue
        missing = [k for k in ROW_FIELDS if r.get(k) is None]
        assert not missing, (r["config"], r["layout"], missing)
        assert r["valid"] == "ok"
        assert r["triangles"] == 20480 and r["build_runs"] == 2
        assert r["mismatch_fraction"] <= 1e-3          # ties on shared edges allowed
        assert r["sah_ratio"] == pytest.approx(1.0)    # midpoint alone: its own reference
    # PoCL read POCL_MAX_PTHREAD_COUNT in each worker: the device saw that many units
    for r in rows:
        if r["config"].startswith("pthread-"):
            assert r["compute_units"] == r["threads"] == int(r["config"][8:-1])


def test_report_only_redoes_summary(quick_run):
    out, _, _ = quick_run
    (out / "summary.md").unlink()
    r = run_bench("--report-only", "--no-plots", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "## By method" in (out / "summary.md").read_text()


def test_bad_options_are_errors(tmp_path):
    r = run_bench("--methods", "nope", "--out", str(tmp_path))
    assert r.returncode != 0 and "--methods" in r.stderr
    r = run_bench("--scenes", "no_such_scene", "--out", str(tmp_path))
    assert r.returncode != 0 and "--scenes" in r.stderr


def test_device_configs_skip_simulators_and_split_threads():
    devs = [{"device": "Oclgrind: Oclgrind Simulator", "platform": "Oclgrind", "name": "Oclgrind Simulator",
             "cpu": True, "usable": False, "oclgrind": True},
            {"device": "Portable Computing Language: pthread-X", "platform": "Portable Computing Language",
             "name": "pthread-X", "cpu": True, "usable": True, "oclgrind": False},
            {"device": "Portable Computing Language: basic-X", "platform": "Portable Computing Language",
             "name": "basic-X", "cpu": True, "usable": True, "oclgrind": False}]
    labels = [c["label"] for c in bench.device_configs(devs, None, [1, 2])]
    assert labels == ["pthread-2t", "pthread-1t", "basic"]
    assert [c["label"] for c in bench.device_configs(devs, "basic", [2])] == ["basic"]
    with pytest.raises(ValueError, match="--devices"):
        bench.device_configs(devs, "oclgrind", [1])


def test_scene_selection_orders_by_size():
    cat = bench.catalogue()
    assert bench.select_scenes("icosphere7,soup_10k,icosphere5", cat) == \
        ["soup_10k", "icosphere5", "icosphere7"]
    assert "icosphere9" in bench.select_scenes("procedural", cat)
    with pytest.raises(ValueError, match="--scenes"):
        bench.select_scenes("nope", cat)


def test_spent_budget_skips_instead_of_running(tmp_path):
    r = run_bench("--quick", "--scenes", "icosphere5", "--methods", "midpoint", "--devices", "pthread",
                  "--threads", "2", "--budget-min", "0", "--no-plots", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert rows and all("time budget" in r["skipped"] for r in rows)
    assert "time budget" in (tmp_path / "summary.md").read_text()


def _bench_module(name):
    import importlib.util
    import pathlib
    path = pathlib.Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_quantized_experiment_is_conservative_and_traces_the_same():
    """bench/bench_quantized.py: every dequantised child box contains the exact one, and
    its patched kernel gives the uncompressed layout's hits."""
    import numpy as np
    from bvhcl import rays, scenes
    bq = _bench_module("bench_quantized")
    mesh = scenes.icosphere(3)
    wide = bvhcl.build(mesh).collapse(8)
    q, misses = bq.quantize(wide.nodes)
    assert misses == 0 and q.shape == (wide.n_nodes, bq.NODE_BYTES)
    import pyopencl as cl
    from bvhcl.device import load_source
    from bvhcl.traverse import query_defines
    from bvhcl.wide import stack_size
    dev, (_, tri8_buf, prims_buf) = wide._device_buffers()
    defines = query_defines(False, True, True, wide.tri_scale, WIDTH=8,
                            STACK_SIZE=stack_size(8, wide.depth))
    k = cl.Program(dev.context, bq._patch(load_source("traverse_wide.cl"))).build(
        options=dev.build_options(defines)).trace_wide
    o, d = rays.random_rays(mesh, 4000, seed=1)
    got, _ = bq.trace(dev, k, dev.to_device(q), wide.n_nodes, tri8_buf, prims_buf, o, d,
                      wide.tri_scale)
    want = wide.intersect(o, d)
    assert (got.prim == want.prim).all() and np.array_equal(got.t, want.t)


def test_textbook_binned_reference_matches_the_builders():
    """bench/bench_binned_reference.py: its sweep is bvhcl's sweep_sah tree (same SAH), the
    sweep in every node is its sweep, and a scene of one leaf costs its triangles."""
    import numpy as np
    from bvhcl import scenes
    ref = _bench_module("bench_binned_reference")
    mesh = scenes.icosphere(3)
    tri = mesh.vertices.astype(np.float64)[mesh.faces]
    lo, hi = tri.min(1), tri.max(1)
    sweep = ref.tree_sah(lo, hi, 0)
    assert sweep == pytest.approx(bvhcl.build(mesh, method="sweep_sah").stats()["sah"], rel=1e-4)
    assert ref.tree_sah(lo, hi, 8) > 0
    assert ref.tree_sah(lo, hi, 8, sweep_above=0) == pytest.approx(sweep)
    assert ref.tree_sah(lo[:3], hi[:3], 8) == pytest.approx(3.0)     # one leaf of 3
    # --widen: 0 is the textbook's bins; a widened range moves the boundaries: centroids
    # 0, 1, 2, 3 in 3 bins split 2 | 2 at the middle boundary, or 1 | 3 with the range
    # grown by one bin at each end (bins of 5/3 over [-1, 4]: 0 alone below 2/3)
    assert ref.tree_sah(lo, hi, 8, widen=0.0) == ref.tree_sah(lo, hi, 8)
    c = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3.0, 0, 0]])
    blo, bhi = c - [0.1, 1, 1], c + [0.1, 1, 1]
    assert ref.best_split(blo, bhi, c, 3)[1].sum() == 2
    assert ref.best_split(blo, bhi, c, 3, widen=1.0)[1].sum() in (1, 3)
