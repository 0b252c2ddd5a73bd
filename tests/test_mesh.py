"""Mesh input forms and validation errors."""
import pathlib

import numpy as np
import pytest

import bvhcl
from bvhcl.mesh import as_mesh

from helpers import real_mesh_path

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float64)
F = np.array([[0, 1, 2], [1, 3, 2]])


def test_forms_agree():
    import trimesh
    a = bvhcl.Mesh(V, F)
    assert a.vertices.dtype == np.float32 and a.faces.dtype == np.uint32
    b = bvhcl.Mesh.from_triangles(V[F])
    c = bvhcl.Mesh.from_trimesh(trimesh.Trimesh(V, F, process=False))
    d = as_mesh((V, F))
    for m in (b, c, d):
        assert np.array_equal(m.triangles(), a.triangles())
    bvh = bvhcl.build(V[F], method="midpoint")      # build accepts the array forms too
    assert len(bvh.prim_ids) == 2


def test_load_file(tmp_path):
    import trimesh
    p = tmp_path / "quad.ply"
    trimesh.Trimesh(V, F, process=False).export(str(p))
    m = bvhcl.Mesh.load(p)
    assert m.n_faces == 2
    bvh = bvhcl.build(str(p), method="midpoint")
    assert bvh.mesh.n_faces == 2


def test_broken_and_empty_files(tmp_path):
    """A truncated binary STL names the header's length, not the optional module that
    trimesh's retry as text lacks; a file that reads as no triangles warns (garbage read
    as OBJ is an empty mesh); an empty file is an empty mesh, quietly."""
    import warnings
    import trimesh
    stl = tmp_path / "cut.stl"
    data = trimesh.Trimesh(V, F, process=False).export(file_type="stl")
    stl.write_bytes(data[:len(data) // 2 + 7])
    with pytest.raises(ValueError, match="cut.stl' could not be read .*incorrect length"):
        bvhcl.Mesh.load(stl)
    junk = tmp_path / "junk.obj"
    junk.write_bytes(b"@@ garbage !!\n")
    with pytest.warns(UserWarning, match="junk.obj': no triangles read from 14 bytes"):
        assert bvhcl.Mesh.load(junk).n_faces == 0
    (tmp_path / "empty.obj").write_text("")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert bvhcl.Mesh.load(tmp_path / "empty.obj").n_faces == 0


def obj_reference(text: str):
    """Triangles of an OBJ text by the book (whitespace-split statements, relative
    indices counted from the vertices before the face, polygons as fans), each as its
    sorted corners, sorted: to compare with Mesh.load, whose fans may start elsewhere."""
    v, tris = [], []
    for line in text.replace("\\\n", " ").splitlines():
        t = line.split()
        if t and t[0] == "v":
            v.append([float(x) for x in t[1:4]])
        elif t and t[0] == "f":
            idx = [int(c.split("/")[0]) for c in t[1:]]
            idx = [i - 1 if i > 0 else len(v) + i for i in idx]
            tris += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    v = np.asarray(v, np.float32)
    return sorted(tuple(sorted(map(tuple, v[list(f)].tolist()))) for f in tris)


def loaded_triangles(m):
    return sorted(tuple(sorted(map(tuple, t.tolist()))) for t in m.vertices[m.faces])


def test_load_real_scene_flattened():
    """The shared Cornell box: faces by relative indices after each object's vertices,
    which trimesh counts back from the file's last vertex; until stop 27 it loaded as
    36 faces over 40 vertices, 6 distinct triangles (bvhcl.mesh_file rewrites them)."""
    path = real_mesh_path("cornell_box")
    if path is None:
        pytest.skip("shared meshes missing")
    m = bvhcl.Mesh.load(path)
    assert m.n_faces == 36
    assert loaded_triangles(m) == obj_reference(pathlib.Path(path).read_text())


@pytest.mark.parametrize("vertices, faces, match", [
    (np.zeros((4, 2)), F, "vertices: expected shape"),
    (V, np.array([0, 1, 2]), "faces: expected shape"),
    (V.astype(str), F, "vertices: expected a float"),
    (V, F.astype(np.float32) + 0.5, "faces: expected an integer"),
    (V, np.array([[0, 1, 4]]), "index past the 4 vertices; first is face 0"),
    (V, np.array([[0, 1, 2], [0, -1, 2]]), "negative indices; first is face 1"),
    # numpy's type tree puts timedelta under the integers
    (V.astype("m8[s]"), F, "vertices: expected a float"),
    (V, F.astype("m8[s]"), "faces: expected an integer"),
    (V.astype(bool), F, "vertices: expected a float"),
])
def test_bad_input(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        bvhcl.Mesh(vertices, faces)


def test_nan_in_used_vertex_named():
    v = V.copy()
    v[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"1 faces use a vertex that is NaN or Inf; first is face 1"):
        bvhcl.Mesh(v, F)
    v[3, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or Inf"):
        bvhcl.build((v, F), method="midpoint")
    # an unused NaN vertex is harmless
    v2 = np.concatenate([V, [[np.nan, 0, 0]]])
    assert bvhcl.Mesh(v2, F).n_faces == 2


def test_float32_overflow_named():
    v = V.copy()
    v[0, 0] = 1e40
    with pytest.raises(ValueError, match="overflows float32"):
        bvhcl.Mesh(v, F)


def test_timedelta_rays_and_refit_refused():
    bvh = bvhcl.build((V, F), method="midpoint")
    o, d = np.zeros((2, 3)), np.ones((2, 3))
    for kw, match in ((dict(origins=o.astype("m8[s]"), directions=d), "origins: expected a float"),
                      (dict(origins=o, directions=d.astype("m8[s]")), "directions: expected a float"),
                      (dict(origins=o, directions=d, tmin=np.zeros(2, "m8[s]")), "tmin: expected a real")):
        for query in (bvh.intersect, bvh.collapse(8).intersect):
            with pytest.raises(ValueError, match=match):
                query(**kw)
    with pytest.raises(ValueError, match="vertices: expected a float"):
        bvh.refit(V.astype("m8[s]"))
    with pytest.raises(ValueError, match="changed: expected 1-d face indices"):
        bvh.refit(V, changed=np.zeros(1, "m8[s]"))


def test_bad_objects():
    with pytest.raises(ValueError, match="does not exist"):
        bvhcl.Mesh.load("/nonexistent/mesh.ply")
    with pytest.raises(ValueError, match="expected a Mesh"):
        as_mesh(42)
    with pytest.raises(ValueError, match=r"triangles: expected shape \(n, 3, 3\)"):
        bvhcl.Mesh.from_triangles(np.zeros((4, 3, 2)))


def test_degenerate_mask():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], np.float32)
    m = bvhcl.Mesh(v, [[0, 1, 2], [0, 0, 3], [0, 1, 3]])
    assert m.degenerate_mask().tolist() == [True, True, False]
    # thin, not degenerate: from the first corner both edges round to (0, -1, -1) in
    # float64, from the second they are exact (hypothesis found a hit on it, rightly)
    v = np.array([[0, 1, 1], [0, 0, 0], [0, 0, 1.3600921458086219e-24]], np.float32)
    m = bvhcl.Mesh(v, [[0, 1, 2]])
    assert m.degenerate_mask().tolist() == [False]
    h = bvhcl.build(m).intersect(np.zeros((1, 3)), [[1, 0, 0]])
    assert h.prim[0] == 0 and h.t[0] == 0.0


def test_shapes_with_no_columns_are_refused():
    with pytest.raises(ValueError, match=r"faces: expected shape \(F, 3\), got \(5, 0\)"):
        bvhcl.Mesh(np.zeros((3, 3)), np.zeros((5, 0), np.int64))
    with pytest.raises(ValueError, match=r"vertices: expected shape \(V, 3\), got \(3, 0\)"):
        bvhcl.Mesh(np.zeros((3, 0)), np.zeros((0, 3), np.int64))
    assert bvhcl.Mesh([], []).n_faces == 0                 # empty inputs stay empty meshes
    # ragged lists name their argument (numpy's "setting an array element with a
    # sequence" named neither)
    with pytest.raises(ValueError, match=r"vertices: a ragged nested list"):
        bvhcl.Mesh([[0, 0, 0], [1, 0]], [[0, 1, 1]])
    with pytest.raises(ValueError, match=r"faces: a ragged nested list"):
        bvhcl.Mesh(np.eye(3), [[0, 1, 2], [0, 1]])


def test_float_face_indices_out_of_range_are_named():
    # 1e20 as an int64 wraps to a negative number: checked before the cast
    with pytest.raises(ValueError, match=r"index past the 6 vertices; first is face 1 \[1e\+20"):
        bvhcl.Mesh(np.zeros((6, 3)), np.array([[0, 1, 2], [1e20, 4, 5]]))


def test_vertices_faces_list_and_triangle_list():
    v, f = np.eye(3), [[0, 1, 2]]
    assert as_mesh([v, f]).n_faces == 1                    # a ragged [vertices, faces] list
    tri = [[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 0, 1], [0, 1, 1]]]
    assert as_mesh(tri).n_faces == 2                       # an (n, 3, 3) nested list
    # [vertices, faces] whatever the shapes: both (3, 3) was read as two triangles, the
    # face indices as corners; both (4, 3) was refused
    v3 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    f3 = np.array([[0, 1, 2], [0, 2, 1], [1, 2, 0]])
    m = as_mesh([v3, f3])
    assert m.n_faces == 3 and (m.faces == f3).all() and len(m.vertices) == 3
    v4 = np.r_[v3, [[1, 1, 0]]]
    f4 = np.array([[0, 1, 2], [1, 2, 3], [0, 2, 3], [0, 1, 3]])
    assert as_mesh([v4, f4]).n_faces == 4 and as_mesh([v4, f3[:2]]).n_faces == 2
    assert as_mesh([v3, v3 + 1]).n_faces == 2              # two float triangles stay two
    # nested lists are triangles, even when one triangle's corners are all integers
    assert as_mesh([[[0.5, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 0, 1], [0, 1, 1]]]).n_faces == 2


def test_mesh_arrays_are_read_only():
    # a tree is built for these positions: changing them in place would leave it stale
    # (refit() of the same array then returned at once as an unchanged frame)
    mesh = bvhcl.Mesh(np.eye(3), [[0, 1, 2]])
    with pytest.raises(ValueError, match="read-only"):
        mesh.vertices += 1
    with pytest.raises(ValueError, match="read-only"):
        mesh.faces[0, 0] = 1
    from bvhcl import scenes
    bvh = bvhcl.build(scenes.icosphere(2))
    bvh.refit(bvh.mesh.vertices * 2)
    with pytest.raises(ValueError, match="read-only"):
        bvh.mesh.vertices[0] = 0


VERTS = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"


@pytest.mark.parametrize("text, match", [
    (VERTS + "f 1 2 3\nf 2 3", r"line 6: 'f 2 3' is a face with fewer than 3 corners"),
    (VERTS + "f 1 2\nf 1 2 3\n", r"line 5: 'f 1 2' is a face with fewer than 3"),
    (VERTS + "f 0 1 2\n", r"line 5: 'f 0 1 2' uses vertex index 0"),
    (VERTS + "f 1 2 3\n  f 1/1 -0/1 3/1\n", r"line 6: 'f 1/1 -0/1 3/1' uses vertex index 0"),
    ("v 0 0 0\nv 1 0 0\nv 0 1", r"line 3: 'v 0 1' is a vertex with fewer than 3"),
    (VERTS + "vt 0 0\nvn 0 0 1\nf 1/1/1 2//1 3/1/1\n", r"line 7: .* mixes corner forms"),
])
def test_malformed_obj_is_refused_with_its_line(tmp_path, text, match):
    """trimesh dropped a face cut short and wired index 0 to another vertex, silently."""
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        bvhcl.Mesh.load(p)


@pytest.mark.parametrize("text, faces", [
    (VERTS + "f -1 -2 -3\n", [[3, 2, 1]]),                     # relative indices
    (VERTS + "f 1 2 3 4\n", [[0, 1, 2], [2, 3, 0]]),            # a quad, cut in two
    (VERTS + "vt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\nf 1//1 2//1 4//1\n",
     [[0, 1, 2], [0, 1, 3]]),
    ("# c\r\n" + VERTS.replace("\n", "\r\n") + "f 1 2 3\r\n", [[0, 1, 2]]),
    ("v 0 0 0 1\nv 1 0 0 1 0 0\nv 0 1 0\nf 1 2 3\n", [[0, 1, 2]]),   # w, colours
    (VERTS + "f 1 2 3\nf 2 3 4", [[0, 1, 2], [1, 2, 3]]),     # no final newline
    (VERTS + "f 1 \\\n2 3\nf 2/1 3/1 \\\r\n4/1\n", [[0, 1, 2], [1, 2, 3]]),  # continued
    ("v 0 0 0\nv 1\x0c0 0\nv 0 1\x0b0\nf 1 2 3\n", [[0, 1, 2]]),   # form feed, vtab
    # what trimesh skipped silently, rewritten for it: an indented or tabbed statement,
    # a byte-order mark, relative indices after later vertices
    ("v 0 0 0\n  v 1 0 0\nv\t0 1 0\nv 0 0 1\n\tf 1 2 3\nf\t2 3 4\n", [[0, 1, 2], [1, 2, 3]]),
    ("\ufeff" + VERTS + "f 1 2 3\n", [[0, 1, 2]]),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 0 0 1\nf -3 -2 -1\nf 1 -3 -1\n",
     [[0, 1, 2], [1, 2, 3], [0, 1, 3]]),
])
def test_well_formed_obj_variants_load(tmp_path, text, faces):
    p = tmp_path / "ok.obj"
    p.write_text(text)
    m = bvhcl.Mesh.load(p)
    got = m.vertices[m.faces].tolist()
    V4 = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert got == [[V4[i] for i in f] for f in faces]


def test_text_ply_and_stl_cut_short_are_refused(tmp_path):
    """trimesh read a text PLY up to the cut (the bunny cut at 90%: 54921 of 69451
    faces; a quad mesh cut with half its quads left read all its triangles) and a text
    STL cut short as no triangles, with only a warning."""
    import trimesh
    tm = trimesh.creation.icosphere(2)
    ply = trimesh.exchange.ply.export_ply(tm, encoding="ascii")
    stl = trimesh.exchange.stl.export_stl_ascii(tm).encode()
    # a cube of quads, 6 faces read as 12 triangles
    quads = (b"ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\n"
             b"property float z\nelement face 6\nproperty list uchar int vertex_indices\n"
             b"end_header\n" + b"".join(b"%d %d %d\n" % (i & 1, i >> 1 & 1, i >> 2)
                                        for i in range(8)) +
             b"4 0 1 3 2\n4 4 6 7 5\n4 0 4 5 1\n4 2 3 7 6\n4 0 2 6 4\n4 1 5 7 3\n")
    lines = r"declares 162 vertex, 320 face \(482 lines\), (\d+) lines follow it"
    for name, data, whole, cut, match in (
            ("a.ply", ply, len(tm.faces), len(ply) - 40, lines),
            # cut after a whole line of vertices (inside a line trimesh errs itself)
            ("b.ply", ply, len(tm.faces), ply.index(b"\n", ply.index(b"end_header") + 400) + 1,
             lines),
            # inside the last face line, after its second corner
            ("c.ply", ply, len(tm.faces), len(ply) - 4,
             r"declares 320 faces, 319 triangles were read \(the file may be cut short"),
            ("d.ply", quads, 12, len(quads) - 30,
             r"declares 8 vertex, 6 face \(14 lines\), 11 lines follow it"),
            ("e.stl", stl, len(tm.faces), len(stl) - 40,
             r"text STL without its closing 'endsolid'")):
        p = tmp_path / name
        p.write_bytes(data)
        assert bvhcl.Mesh.load(p).n_faces == whole
        p.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=match):
            bvhcl.Mesh.load(p)
    # complete text STLs as other writers end them: upper case, NULs, a long blank tail
    for tail in (b"ENDSOLID x\n", b"endsolid x\n\x00\x00\x1a", b"endsolid\n" + b" \n" * 40000):
        p.write_bytes(stl[:stl.rindex(b"endsolid")] + tail)
        assert bvhcl.Mesh.load(p).n_faces == len(tm.faces)
    # a text PLY without faces (a point cloud) is an empty mesh, as before
    cloud = trimesh.exchange.ply.export_ply(trimesh.PointCloud(tm.vertices), encoding="ascii")
    p = tmp_path / "cloud.ply"
    p.write_bytes(cloud)
    with pytest.warns(UserWarning, match="no triangles read"):
        assert bvhcl.Mesh.load(p).n_faces == 0
    # a binary STL whose 80-byte header starts with "solid" is not taken for text
    binary = trimesh.exchange.stl.export_stl(tm)
    p = tmp_path / "d.stl"
    p.write_bytes(b"solid" + binary[5:])
    assert bvhcl.Mesh.load(p).n_faces == len(tm.faces)


@pytest.mark.skipif(not pathlib.Path("/proc/self/mem").exists(), reason="needs /proc")
def test_unreadable_mesh_file_is_a_value_error(tmp_path):
    """Reading an OBJ for its checks raised a bare OSError (here EIO from /proc/self/mem)."""
    p = tmp_path / "x.obj"
    p.symlink_to("/proc/self/mem")
    with pytest.raises(ValueError, match="x.obj' could not be read .*OSError"):
        bvhcl.Mesh.load(p)
