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
    with pytest.raises(ValueError, match="not a readable"):
        bvhcl.load(junk)
    with pytest.raises(ValueError, match="no such file"):
        bvhcl.load(tmp_path / "missing.npz")
    nodes = z["nodes"].copy()
    nodes["first"][0] = 0
    broken = tmp_path / "broken.npz"
    np.savez(broken, **{**z, "nodes": nodes})
    with pytest.raises(ValueError, match="corrupt bvhcl file: node 0"):
        bvhcl.load(broken)
