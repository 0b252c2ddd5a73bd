"""Robust files and meshes: truncated, corrupted or altered .npz files and broken mesh
input raise a clear ValueError; nothing crashes, hangs or yields a tree that fails
validate()."""
import io
import json
import zipfile

import numpy as np
import pytest

import bvhcl
from bvhcl import scenes


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=bvhcl.methods()[0])
    path = tmp_path_factory.mktemp("bvh") / "ok.bvh.npz"
    bvh.save(path)
    return bvh, path


def arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write(path, data):
    with open(path, "wb") as f:
        np.savez(f, **data)
    return path


def test_round_trip(saved):
    bvh, path = saved
    b = bvhcl.load(path)
    assert (b.nodes.tobytes() == bvh.nodes.tobytes()) and (b.prim_ids == bvh.prim_ids).all()
    o = np.zeros((50, 3), np.float32)
    d = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    assert (b.intersect(o, d).prim == bvh.intersect(o, d).prim).all()


@pytest.mark.parametrize("frac", [0.0, 0.1, 0.5, 0.9, 0.999])
def test_truncated(saved, tmp_path, frac):
    raw = saved[1].read_bytes()
    p = tmp_path / "cut.npz"
    p.write_bytes(raw[: int(len(raw) * frac)])
    with pytest.raises(ValueError, match="cut.npz"):
        bvhcl.load(p)


def test_flipped_bytes(saved, tmp_path):
    """Random byte corruption anywhere: a ValueError, or (if the damage misses
    everything that matters) a tree that still validates."""
    raw = bytearray(saved[1].read_bytes())
    rng = np.random.default_rng(0)
    for trial in range(40):
        b = bytearray(raw)
        for k in rng.integers(0, len(b), 1 + trial % 4):
            b[k] ^= 1 << int(rng.integers(0, 8))
        p = tmp_path / f"flip{trial}.npz"
        p.write_bytes(bytes(b))
        try:
            t = bvhcl.load(p)
        except ValueError:
            continue
        t.validate()


def test_not_npz(tmp_path):
    for name, content in [("empty.npz", b""), ("text.npz", b"hello"),
                          ("zip.npz", _zip_with("x.txt", b"abc"))]:
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(ValueError):
            bvhcl.load(p)
    # what is not a zip archive says so (np.load read a .npy as an array, whose error
    # was about the context manager protocol, and took text for pickled data)
    np.save(tmp_path / "a.npy", np.zeros(3))
    (tmp_path / "t.txt").write_text("hello")
    for name in ("a.npy", "t.txt", "empty.npz", "text.npz"):
        with pytest.raises(ValueError, match=f"{name}: not a bvhcl .npz file .not a zip"):
            bvhcl.load(tmp_path / name)
    with pytest.raises(ValueError, match="no such file"):
        bvhcl.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError):
        bvhcl.load(tmp_path)          # a directory


def _zip_with(name, data):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr(name, data)
    return buf.getvalue()


def _altered(saved, tmp_path, fn):
    data = arrays(saved[1])
    fn(data)
    return write(tmp_path / "alt.npz", data)


def _meta(**change):
    def fn(data):
        m = json.loads(str(data["meta"]))
        m.update(change)
        data["meta"] = np.array(json.dumps(m))
    return fn


def _nodes(field, value, index=0):
    def fn(data):
        n = data["nodes"].copy()
        n[field][index] = value
        data["nodes"] = n
    return fn


ALTERATIONS = {
    "format": _meta(format="other"),
    "version": _meta(version=99),
    "depth": _meta(depth=1),
    "depth_huge": _meta(depth=10 ** 6),
    "depth_str": _meta(depth="x"),
    "leaf_size": _meta(leaf_size="four"),
    "no_meta": lambda d: d.pop("meta"),
    "meta_garbage": lambda d: d.update(meta=np.array("{not json")),
    "meta_list": lambda d: d.update(meta=np.array("[1, 2]")),
    "options_list": _meta(options=[1]),
    "options_null": _meta(options=None),
    "no_nodes": lambda d: d.pop("nodes"),
    "no_faces": lambda d: d.pop("faces"),
    "nodes_dtype": lambda d: d.update(nodes=d["nodes"].view(np.float32)),
    "nodes_2d": lambda d: d.update(nodes=d["nodes"].reshape(-1, 1)),
    "prims_dtype": lambda d: d.update(prim_ids=d["prim_ids"].astype(np.int64)),
    "prims_short": lambda d: d.update(prim_ids=d["prim_ids"][:-1]),
    "prims_dup": lambda d: d["prim_ids"].__setitem__(0, d["prim_ids"][1]),
    "prims_range": lambda d: d["prim_ids"].__setitem__(0, 10 ** 9),
    "child_self": _nodes("first", 0),
    "child_past": _nodes("first", 2 ** 31),
    "leaf_count": _nodes("count", 2 ** 31, -1),
    "box_nan": _nodes("lo", np.nan, 3),
    "box_shrunk": _nodes("hi", -1e30, 2),
    "no_nodes_left": lambda d: d.update(nodes=d["nodes"][:1]),
    "vertex_nan": lambda d: d["vertices"].__setitem__((0, 0), np.nan),
    "face_range": lambda d: d["faces"].__setitem__((0, 0), 10 ** 6),
    "face_negative": lambda d: d.update(faces=d["faces"].astype(np.int64) - 1),
    "faces_float": lambda d: d.update(faces=d["faces"].astype(np.float32) + 0.5),
    "vertices_moved": lambda d: d.update(vertices=d["vertices"] * 2),
    "object_array": lambda d: d.update(prim_ids=np.array([object()] * 3)),
}


@pytest.mark.parametrize("what", list(ALTERATIONS))
def test_altered_arrays(saved, tmp_path, what):
    if what == "object_array":       # savez would pickle it; load refuses pickles
        data = arrays(saved[1])
        buf = io.BytesIO()
        np.savez(buf, **{**data, "prim_ids": np.array([object()] * 3)})
        p = tmp_path / "alt.npz"
        p.write_bytes(buf.getvalue())
    else:
        p = _altered(saved, tmp_path, ALTERATIONS[what])
    with pytest.raises(ValueError, match="alt.npz"):
        bvhcl.load(p)


BAD_MESHES = {
    "nan_vertex": (lambda: (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]]), "NaN"),
    "inf_vertex": (lambda: (np.array([[0, 0, 0], [1, 0, 0], [np.inf, 1, 0]]), [[0, 1, 2]]), "NaN or Inf"),
    "overflow": (lambda: (np.array([[0, 0, 0], [1, 0, 0], [1e39, 1, 0]]), [[0, 1, 2]]), "overflows"),
    "index_past": (lambda: (np.zeros((3, 3)), [[0, 1, 3]]), "index past"),
    "negative": (lambda: (np.zeros((3, 3)), [[0, -1, 2]]), "negative"),
    "faces_shape": (lambda: (np.zeros((3, 3)), [[0, 1]]), "faces"),
    "faces_float": (lambda: (np.zeros((3, 3)), [[0, 1, 2.5]]), "faces"),
    "faces_str": (lambda: (np.zeros((3, 3)), [["a", "b", "c"]]), "faces"),
    "vertices_shape": (lambda: (np.zeros((3, 2)), [[0, 1, 2]]), "vertices"),
    "vertices_str": (lambda: (np.array([["a"] * 3] * 3), [[0, 1, 2]]), "vertices"),
    "vertices_complex": (lambda: (np.zeros((3, 3), complex), [[0, 1, 2]]), "vertices"),
}


@pytest.mark.parametrize("what", list(BAD_MESHES))
def test_bad_meshes(what):
    make, msg = BAD_MESHES[what]
    v, f = make()
    with pytest.raises(ValueError, match=msg):
        bvhcl.Mesh(v, f)
    with pytest.raises(ValueError):
        bvhcl.build((v, f), method=bvhcl.methods()[0])


def test_nan_in_unused_vertex_is_fine():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]])
    bvh = bvhcl.build((v, [[0, 1, 2]]), method=bvhcl.methods()[0])
    bvh.validate()
    assert bvh.intersect([[0.2, 0.2, -1]], [[0, 0, 1]]).prim[0] == 0


@pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nelement vertex 3\n",
                                     b"solid x\nfacet normal 0 0 1\n", b"\x00\xff" * 100,
                                     b"v 0 0 0\nv 1 0 0\nf 1 2 9\n"])
@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl"])
def test_broken_mesh_files(tmp_path, content, suffix):
    p = tmp_path / ("broken" + suffix)
    p.write_bytes(content)
    try:
        mesh = bvhcl.Mesh.load(p)
    except ValueError:
        return
    bvhcl.build(mesh, method=bvhcl.methods()[0]).validate()   # what did load is usable
