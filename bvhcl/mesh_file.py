"""What trimesh reads leniently from mesh files, refused with the file's line: Mesh.load
runs these around trimesh.load. Each case below loaded without an error before:

- OBJ: a face with fewer than 3 corners (a file cut short inside a face line) was
  dropped; a face using vertex index 0 (OBJ counts from 1) was wired to another vertex;
  a face mixing corner forms (1/1/1 next to 2//1) became a point. A vertex with fewer
  than 3 coordinates was an error already, but one that named no line.
- ASCII PLY cut short: the faces (or vertices) past the cut were dropped, leaving fewer
  than the header declares (the bunny cut at 90%: 54921 of 69451 faces, no warning).
- ASCII STL cut short (no `endsolid`): no triangles at all, with only a warning.

A cut that happens to leave a well-formed line (inside a number: `f 1 2 145` cut to
`f 1 2 1`) cannot be told from a real file: OBJ has no counts. Binary PLY and STL
declare their sizes and trimesh checks them."""
from __future__ import annotations

import pathlib
import re

import numpy as np

_PLY_ELEMENT = re.compile(rb"^element[ \t]+(\w+)[ \t]+(\d+)", re.M)


def check_before(path: pathlib.Path) -> None:
    """Checks that need only the file (trimesh picks its reader by the suffix too)."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        _check_obj(path, path.read_bytes())
    elif suffix == ".stl":
        _check_ascii_stl(path)


def check_after(path: pathlib.Path, n_vertices: int, n_faces: int) -> None:
    """Checks against what trimesh read."""
    if path.suffix.lower() == ".ply":
        _check_ascii_ply(path, n_vertices, n_faces)


def _fail(path, data: bytes, at: int, what: str):
    line_no = data.count(b"\n", 0, at) + 1
    end = data.find(b"\n", at)
    line = data[at:end if end >= 0 else len(data)].strip().decode("utf-8", "replace")
    raise ValueError(f"mesh file {str(path)!r} line {line_no}: {line[:80]!r} {what}")


_SEPARATOR = np.zeros(256, bool)
_SEPARATOR[[9, 10, 13, 32]] = True


def _check_obj(path, data: bytes):
    """The first malformed face or vertex statement, by numpy over the file's tokens
    (regular expressions over the lines took ~0.3 s for the 4 MB armadillo, half of
    trimesh's own load). A trailing comment adds tokens: it can hide a short statement,
    never make one up."""
    if not data:
        return
    a = np.frombuffer(data + b"\n\n\n", np.uint8)        # padded: T + 2 stays inside
    sep = _SEPARATOR[a]
    start = ~sep
    start[1:] &= sep[:-1]
    tok = np.flatnonzero(start)                         # where each token starts
    if not len(tok):
        return
    line = np.searchsorted(np.flatnonzero(a == 10), tok)  # the line of each token
    first = np.ones(len(tok), bool)
    first[1:] = line[1:] != line[:-1]
    heads = np.flatnonzero(first)
    # one-letter statements: f (face), v (vertex); their token counts include the letter
    letter = np.where(_SEPARATOR[a[tok[heads] + 1]], a[tok[heads]], 0)
    count = np.diff(np.append(heads, len(tok)))
    bad = [(tok[heads[(letter == ord("f")) & (count < 4)]],
            "is a face with fewer than 3 corners (the file may be cut short)"),
           (tok[heads[(letter == ord("v")) & (count < 4)]],
            "is a vertex with fewer than 3 coordinates (the file may be cut short)")]
    # a face corner whose vertex index is 0 (or +0, -0): '0' then '/' or a separator
    in_face = (letter == ord("f"))[np.cumsum(first) - 1] & ~first
    c0, c1, c2 = a[tok], a[tok + 1], a[tok + 2]
    ends = _SEPARATOR | (np.arange(256) == ord("/"))
    zero = (c0 == ord("0")) & ends[c1] | \
        ((c0 == ord("+")) | (c0 == ord("-"))) & (c1 == ord("0")) & ends[c2]
    bad.append((tok[in_face & zero], "uses vertex index 0 (OBJ indices start at 1)"))
    # corners of one face in different forms (1/1/1 next to 2//1): trimesh made the face
    # a point. A corner's form: its slashes and whether two are adjacent; corners after
    # a comment's '#' are not compared.
    slash = a == ord("/")
    form = 3 * np.add.reduceat(slash, tok) + np.add.reduceat(slash & np.roll(slash, -1), tok)
    hashes = np.cumsum(c0 == ord("#"))
    in_comment = hashes - (hashes - (c0 == ord("#")))[heads][np.cumsum(first) - 1] > 0
    corner = in_face & ~in_comment
    mixed = corner[1:] & corner[:-1] & ~first[:-1] & (form[1:] != form[:-1])
    bad.append((tok[1:][mixed], "mixes corner forms (v, v/vt, v//vn, v/vt/vn) in one face"))
    found = [(int(at[0]), what) for at, what in bad if len(at)]
    if found:
        at, what = min(found)
        line_start = data.rfind(b"\n", 0, at) + 1
        _fail(path, data, line_start, what)


def _check_ascii_stl(path):
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
        if not head.lstrip().startswith(b"solid"):
            return
        # a binary STL may start with "solid" too: its length matches its count
        if size >= 84 and 84 + 50 * int.from_bytes(head[80:84], "little") == size:
            return
        f.seek(max(0, size - 1024))
        tail = f.read()
    last = tail.rstrip().rsplit(b"\n", 1)[-1].strip()
    if not last.startswith(b"endsolid"):
        raise ValueError(f"mesh file {str(path)!r}: text STL without its closing "
                         f"'endsolid' (the file may be cut short; it ends in "
                         f"{last[-60:].decode('utf-8', 'replace')!r})")


def _check_ascii_ply(path, n_vertices: int, n_faces: int):
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0 or b"format ascii" not in head[:end]:
        return
    declared = {m.group(1): int(m.group(2)) for m in _PLY_ELEMENT.finditer(head[:end])}
    # trimesh cuts polygons into triangles, so a complete file never reads fewer
    for name, got in ((b"vertex", n_vertices), (b"face", n_faces)):
        want = declared.get(name)
        if want is not None and got < want:
            raise ValueError(f"mesh file {str(path)!r}: its header declares {want} "
                             f"{name.decode()} elements, {got} were read (the file may "
                             f"be cut short)")
