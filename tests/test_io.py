"""save() / bvhcl.load() round trip and refusal of files it does not understand."""
import json

import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes


@pytest.mark.parametrize("method", bvhcl.methods())
def test_round_trip(tmp_path, method):
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=method)
    p = tmp_path / "t.bvh.npz"
    bvh.save(p)
    back = bvhcl.load(p)
    assert back.nodes.tobytes() == bvh.nodes.tobytes()
    assert (back.prim_ids == bvh.prim_ids).all() and back.depth == bvh.depth
    assert back.method == method and back.stats()["sah"] == pytest.approx(bvh.stats()["sah"])
    o, d = rays.random_rays(mesh, 500)
    assert (back.intersect(o, d).prim == bvh.intersect(o, d).prim).all()


def test_refuses_other_files(tmp_path):
    bvh = bvhcl.build(scenes.icosphere(1), method=bvhcl.methods()[0])
    p = tmp_path / "t.npz"
    bvh.save(p)
    z = dict(np.load(p))
    meta = json.loads(str(z["meta"]))
    meta["version"] = 99
    bad = tmp_path / "v99.npz"
    np.savez(bad, **{**z, "meta": np.array(json.dumps(meta))})
    with pytest.raises(ValueError, match="file version 99"):
        bvhcl.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.arange(3))
    with pytest.raises(ValueError, match="no bvhcl metadata"):
        bvhcl.load(other)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a bvhcl .npz file .not a zip archive"):
        bvhcl.load(junk)
    with pytest.raises(ValueError, match="no such file"):
        bvhcl.load(tmp_path / "missing.npz")
    nodes = z["nodes"].copy()
    nodes["first"][0] = 0
    broken = tmp_path / "broken.npz"
    np.savez(broken, **{**z, "nodes": nodes})
    with pytest.raises(ValueError, match="corrupt bvhcl file: node 0"):
        bvhcl.load(broken)
    # integer metadata must be integers: 12.7 or "12" used to load as 12
    for tree, name in ((bvh, "binary"), (bvh.collapse(8), "wide")):
        tree.save(p)
        z = dict(np.load(p))
        for key in ("depth", "leaf_size") + (("width",) if name == "wide" else ()):
            meta = json.loads(str(z["meta"]))
            for bad_value in (meta[key] + 0.7, str(meta[key])):
                meta[key] = bad_value
                np.savez(bad, **{**z, "meta": np.array(json.dumps(meta))})
                with pytest.raises(ValueError, match=f"{key}|width"):
                    bvhcl.load(bad)


def test_numpy_option_values_save_and_load(tmp_path):
    # build() takes numpy integers as options; they are kept as plain values, which the
    # JSON metadata needs (save() used to fail halfway and leave an empty file)
    mesh = scenes.icosphere(2)
    for method, opts in (("binned_sah", {"bins": np.int32(16)}), ("ploc", {"radius": np.int64(8)}),
                         ("lbvh", {"morton_bits": np.int64(63)})):
        bvh = bvhcl.build(mesh, method=method, **opts)
        assert all(type(v) in (int, float, str, bool) for v in bvh.options.values())
        bvh.save(tmp_path / "t.npz")
        assert bvhcl.load(tmp_path / "t.npz").options == bvh.options


def test_failed_save_keeps_the_existing_file(tmp_path, monkeypatch):
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh)
    path = tmp_path / "t.npz"
    bvh.save(path)
    before = path.read_bytes()

    def broken(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="t.npz: cannot write"):
        bvh.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert list(tmp_path.iterdir()) == [path]          # no temporary file left behind
    with pytest.raises(ValueError, match="no_such_dir does not exist"):
        bvh.save(tmp_path / "no_such_dir" / "t.npz")


def test_load_refuses_a_bad_leaf_policy(tmp_path):
    bvh = bvhcl.build(scenes.icosphere(2))
    bvh.save(tmp_path / "t.npz")
    data = dict(np.load(tmp_path / "t.npz"))
    meta = json.loads(str(data["meta"]))
    meta["leaf_size"] = -3
    data["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ValueError, match="leaf_size: expected an integer"):
        bvhcl.load(tmp_path / "bad.npz")


def test_save_through_a_symlink_and_from_threads(tmp_path):
    import threading
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh)
    real = tmp_path / "real.npz"
    bvhcl.build(scenes.icosphere(1)).save(real)
    link = tmp_path / "link.npz"
    link.symlink_to(real)
    bvh.save(link)                                  # through the link: the link stays
    assert link.is_symlink() and bvhcl.load(real).mesh.n_faces == mesh.n_faces
    errors = []

    def save():
        try:
            bvh.save(tmp_path / "same.npz")
        except Exception as e:                      # noqa: BLE001 (collected for the assert)
            errors.append(e)
    threads = [threading.Thread(target=save) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and bvhcl.load(tmp_path / "same.npz").mesh.n_faces == mesh.n_faces
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.npz", "real.npz", "same.npz"]


def _write_obj(path, mesh):
    with open(path, "w") as f:
        f.writelines(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices)
        f.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces)


def test_paths_as_bytes_and_bad_paths(tmp_path):
    """Paths may be str, bytes or os.PathLike; an empty one, a missing directory or a
    non-path is a ValueError naming it, with nothing written."""
    bvh = bvhcl.build(scenes.icosphere(1))
    mesh_file = tmp_path / "m.obj"                 # build() takes a bytes path too
    _write_obj(mesh_file, bvh.mesh)
    assert bvhcl.build(bytes(mesh_file)).n_nodes == bvhcl.build(str(mesh_file)).n_nodes
    mesh_file.unlink()
    for tree in (bvh, bvh.collapse(8)):
        target = bytes(tmp_path / "t.npz")
        tree.save(target)
        assert bvhcl.load(target).n_nodes == tree.n_nodes
        for bad, match in (("", "path: empty"), (3, "expected a file path, got int"),
                           (tmp_path / "no" / "x.npz", "directory .* does not exist")):
            with pytest.raises(ValueError, match=match):
                tree.save(bad)
    with pytest.raises(ValueError, match="expected a file path"):
        bvhcl.load(3.5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]


def test_save_refuses_what_is_not_a_regular_file(tmp_path):
    """The temporary file is renamed over the target: over a FIFO or a device that would
    replace it with a file (as root, /dev/null). A directory is refused the same way."""
    import os
    import stat
    bvh = bvhcl.build(scenes.icosphere(1))
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for target in (fifo, tmp_path):
        with pytest.raises(ValueError, match="path: .* not a regular file"):
            bvh.save(target)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    with pytest.raises(ValueError, match="not a regular file"):
        bvh.collapse(8).save(fifo)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]


def test_save_modes_and_no_fallback_on_a_full_disk(tmp_path, monkeypatch):
    import errno
    import os
    import stat
    from bvhcl import bvh as bvh_module
    tree = bvhcl.build(scenes.icosphere(2))
    old = os.umask(0o077)
    try:
        tree.save(tmp_path / "private.npz")          # a new file honours the umask
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "private.npz").stat().st_mode) == 0o600
    path = tmp_path / "t.npz"
    tree.save(path)
    before = path.read_bytes()

    def full(target):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(bvh_module, "_new_file_beside", full)
    with pytest.raises(OSError, match="t.npz: cannot write .No space left"):
        tree.save(path)                              # no write-in-place fallback here
    assert path.read_bytes() == before
