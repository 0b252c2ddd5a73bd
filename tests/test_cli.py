"""The command line: devices, build (with --out), trace, demo."""
import subprocess
import sys

import bvhcl


def run(*args):
    return subprocess.run([sys.executable, "-m", "bvhcl", *args], capture_output=True, text=True,
                          timeout=300)


def test_devices():
    r = run("devices")
    assert r.returncode == 0 and "pthread" in r.stdout


def test_device_index_is_the_listed_one(tmp_path):
    """--device N picks line [N] of `bvhcl devices` (a bare number once meant pyopencl's
    platform N, which lists Oclgrind first here)."""
    from bvhcl import scenes
    small, mesh = tmp_path / "small.obj", scenes.icosphere(1)
    small.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices) +
                     "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces))
    listed = run("devices").stdout.splitlines()
    for i, line in enumerate(listed[:2]):
        r = run("build", str(small), "--method", "midpoint", "--device", str(i))
        assert r.returncode == 0, r.stderr
        name = line.split("] ", 1)[1].split("  (")[0]
        assert f"device {name}" in r.stdout, (line, r.stdout)


def test_build_and_save(tmp_path):
    out = tmp_path / "b.npz"
    r = run("build", "--method", "midpoint", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "sah" in r.stdout and "finalize" in r.stdout
    assert bvhcl.load(out).mesh.n_faces > 1000


def test_trace_agrees_with_embree():
    r = run("trace", "--method", "midpoint", "--rays", "random", "--n", "20000")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "mismatches vs Embree 0 " in r.stdout


def test_bad_method_is_an_error():
    r = run("build", "--method", "nope")
    assert r.returncode != 0 and "invalid choice" in r.stderr


def test_demo_of_a_mesh_without_faces(tmp_path):
    """An empty mesh file: demo reports it (its builds used to have no timings: KeyError)."""
    empty = tmp_path / "empty.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    out = run("demo", str(empty))
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr


def test_bad_input_is_one_error_line(tmp_path):
    # what the library refuses, and bad counts, end in "bvhcl <cmd>: error: ..." with
    # status 2, as argparse's own errors do, never in a traceback
    cases = [(("build", str(tmp_path / "none.obj")), "does not exist"),
             (("build", str(tmp_path)), "is a directory"),
             (("build", "--leaf-size", "0"), "leaf_size: expected an integer"),
             (("build", "--device", "99"), "index 99 out of range"),
             (("build", "--device", "0:99"), "no such platform:device"),
             (("stress", "--small", "--cases", "flat", "--device", "99"), "index 99 out of range"),
             (("build", "--runs", "0"), "expected an integer >= 1"),
             (("build", "--out", str(tmp_path / "no_dir" / "x.npz")), "does not exist"),
             (("trace", "--leaf-size", "2"), "bvhcl trace: error: unrecognized arguments"),
             (("bench", "--list", "--threads", "x"), "bvhcl bench: error: argument --threads"),
             (("bench", "--list", "--threads", "0"), "expected an integer >= 1"),
             (("bench", "--list", "--rays", "0"), "expected an integer >= 1"),
             (("bench", "--list", "--methods", "nope"), "bvhcl bench: error: --methods"),
             (("bench", "--list", "--scenes", "nope"), "bvhcl bench: error: --scenes"),
             (("bench", "--list", "--devices", "nope"), "bvhcl bench: error: --devices"),
             (("bench", "--report-only", "--out", str(tmp_path)), "results.json: no such file"),
             (("trace", "--n", "-5"), "expected an integer >= 1"),
             (("stress", "--small", "--cases", "flat", "--rays", "-1"), "expected an integer >= 1"),
             (("stress", "--small", "--cases", "flat", "--methods", "nosuch"), "unknown method")]
    for k, text in enumerate(("{}", '{"rows": [1], "meta": {}}', '{"rows": [], "meta": {}}')):
        (tmp_path / f"bad{k}").mkdir()
        (tmp_path / f"bad{k}" / "results.json").write_text(text)
        cases.append((("bench", "--report-only", "--out", str(tmp_path / f"bad{k}")),
                      "not a bench results file"))
    cases.append((("build", "--out", ""), "path: empty"))
    for args, msg in cases:
        r = run(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        if "--out" in args and args[0] == "build":
            assert r.stdout == "", "the bad --out is found before the build"
