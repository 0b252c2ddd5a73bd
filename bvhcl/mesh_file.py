"""What trimesh reads wrongly from mesh files without an error: Mesh.load hands trimesh
the file through source() and checks what it read with check_after().

OBJ text that trimesh misreads is rewritten for it: statements it skips (its vertex
parser splits the text at "\\nv "), a `v`, `vt`, `vn` or `f` indented or followed by a
tab, and a UTF-8 byte-order mark before the first; relative (negative) indices, which it
counts back from the file's last vertex instead of the face's. Skipping a vertex points
every later index one vertex further. The shared Cornell box has both (48 of its 72
vertices are `v<tab>`: trimesh parsed 24; faces by relative indices after each
object's vertices) and read as 36 faces over 40 vertices, 6 distinct triangles.
Refused, with the file's line:

- OBJ: a face with fewer than 3 corners (a file cut short inside a face line; trimesh
  dropped it), a face using vertex index 0 (OBJ counts from 1; wired to another vertex),
  a face mixing corner forms (1/1/1 next to 2//1; made a point), a vertex with fewer
  than 3 coordinates (an error already, but one that named no line).
- ASCII PLY with fewer lines after its header than the elements it declares (cut
  short: the bunny cut at 90% read 54921 of 69451 faces, silently), or fewer triangles
  read than its faces (faces of under 3 corners, dropped).
- ASCII STL cut short (no `endsolid`): no triangles at all, with only a warning.

Left: a cut that leaves a well-formed line (inside a number: `f 1 2 145` cut to
`f 1 2 1`) cannot be told from a real file, OBJ has no counts. Binary PLY and STL
declare their sizes and trimesh checks them."""
from __future__ import annotations

import io
import pathlib
import re

import numpy as np

_PLY_ELEMENT = re.compile(rb"^element[ \t]+(\w+)[ \t]+(\d+)", re.M)
_BOM = b"\xef\xbb\xbf"
# indentation, and whitespace other than one space after a statement's keyword
_OBJ_SKIPPED = re.compile(rb"^[ \t\x0b\x0c]*(vt|vn|v|f)[ \t\x0b\x0c]+", re.M)


def source(path: pathlib.Path):
    """What trimesh.load should read: the path, or the OBJ text rewritten where trimesh
    would skip statements (io.BytesIO). Raises ValueError for the refused cases above
    and for a file that cannot be read."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            data = path.read_bytes()
            text = data[len(_BOM):] if data.startswith(_BOM) else data
            skipped, relative = _check_obj(path, text)
            if relative:
                return io.BytesIO(_absolute_indices(text))
            if skipped or text is not data:
                return io.BytesIO(_OBJ_SKIPPED.sub(rb"\1 ", text) if skipped else text)
        elif suffix == ".stl":
            _check_ascii_stl(path)
    except OSError as e:
        raise ValueError(f"mesh file {str(path)!r} could not be read "
                         f"({type(e).__name__}: {e})") from None
    return str(path)


def check_after(path: pathlib.Path, n_faces: int) -> None:
    """Checks the count of triangles trimesh read against the file's own (ASCII PLY)."""
    if path.suffix.lower() == ".ply":
        _check_ascii_ply(path, n_faces)


def _fail(path, data: bytes, at: int, what: str):
    line_no = data.count(b"\n", 0, at) + 1
    end = data.find(b"\n", at)
    line = data[at:end if end >= 0 else len(data)].strip().decode("utf-8", "replace")
    raise ValueError(f"mesh file {str(path)!r} line {line_no}: {line[:80]!r} {what}")


# token separators: Python's split() (trimesh's) takes \t \n \x0b \x0c \r \x1c-\x1f and
# space for whitespace; the other control bytes do not occur in a text OBJ, and one
# comparison is ~10x cheaper than a table lookup per byte
_SEPARATOR = np.arange(256) <= 32
_CORNER_END = _SEPARATOR | (np.arange(256) == ord("/"))
OBJ_CHUNK = 1 << 23      # bytes scanned at a time (~12x that in numpy temporaries)


def _absolute_indices(text: bytes) -> bytes:
    """The OBJ text with relative (negative) indices made absolute, counted from the
    statements before each face as OBJ defines them (trimesh counts back from the last
    vertex of the file, which is right only where every vertex comes before every face),
    and v, vt, vn and f statements re-spaced as trimesh reads them. A Python pass over
    the lines, for files that use relative indices."""
    counts = {b"v": 0, b"vt": 0, b"vn": 0}
    kinds = (b"v", b"vt", b"vn")
    out = []
    for line in text.replace(b"\\\r\n", b" ").replace(b"\\\n", b" ").split(b"\n"):
        t = line.split()
        if t and t[0] in counts:
            counts[t[0]] += 1
            line = b" ".join(t)
        elif t and t[0] == b"f":
            corners = []
            for c in t[1:]:
                parts = c.split(b"/")
                for j, part in enumerate(parts[:3]):
                    if part.startswith(b"-") and part[1:].isdigit():
                        parts[j] = b"%d" % (counts[kinds[j]] + int(part) + 1)
                corners.append(b"/".join(parts))
            line = b"f " + b" ".join(corners)
        out.append(line)
    return b"\n".join(out)


def _check_obj(path, text: bytes):
    """Raises for the first malformed face or vertex statement of `text` (the file's
    bytes less a byte-order mark), by numpy over each chunk's tokens (regular
    expressions over the lines took ~0.3 s for the 4 MB armadillo, half of trimesh's own
    load). Returns (whether trimesh would skip statements, whether faces use relative
    indices): source() rewrites both for trimesh. A
    trailing comment adds tokens: it can hide a short statement, never make one up
    (trimesh refuses comments after a face anyway)."""
    # trimesh joins a line ending in a backslash to the next: blanked in place, so that
    # offsets stay those of `text` (line numbers are counted there)
    joined = text
    if b"\\" in text:                                  # one memchr; the replaces scan slowly
        joined = text.replace(b"\\\r\n", b"   ").replace(b"\\\n", b"  ")
    at, skipped, relative = 0, False, False
    while at < len(joined):
        end = joined.find(b"\n", at + OBJ_CHUNK)
        end = len(joined) if end < 0 else end + 1
        found, skips, rel = _obj_chunk_error(joined[at:end])
        skipped |= skips
        relative |= rel
        if found:
            where, what = found
            _fail(path, text, text.rfind(b"\n", 0, at + where) + 1, what)
        at = end
    return skipped, relative


def _obj_chunk_error(chunk: bytes):
    """((offset in chunk, message) of the first bad statement or None, whether trimesh
    would skip a statement, whether a face uses a relative index) for whole lines."""
    a = np.frombuffer(chunk + b"\n\n\n", np.uint8)        # padded: tok + 2 stays inside
    sep = a <= 32                                       # _SEPARATOR[a]
    start = ~sep
    start[1:] &= sep[:-1]
    tok = np.flatnonzero(start)                         # where each token starts
    if not len(tok):
        return None, False, False
    first = np.zeros(len(tok) + 1, bool)                # the first token of each line:
    first[np.searchsorted(tok, np.flatnonzero(a == 10))] = True   # the next after a \n
    first = first[:-1]
    first[0] = True
    heads = np.flatnonzero(first)
    hp = tok[heads]
    # one-letter statements: f (face), v (vertex); their token counts include the letter
    letter = np.where(_SEPARATOR[a[hp + 1]], a[hp], 0)
    face, vert = letter == ord("f"), letter == ord("v")
    count = np.diff(np.append(heads, len(tok)))
    # trimesh reads v, vt, vn and f only at a line's start and followed by a space
    v2 = (a[hp] == ord("v")) & ((a[hp + 1] == ord("t")) | (a[hp + 1] == ord("n"))) & \
        _SEPARATOR[a[hp + 2]]
    after = np.where(v2, a[hp + 2], a[hp + 1])
    indented = (hp > 0) & (a[np.maximum(hp - 1, 0)] != 10)
    skips = bool(((face | vert | v2) & (indented | (after != 32))).any())
    bad = [(hp[face & (count < 4)],
            "is a face with fewer than 3 corners (the file may be cut short)"),
           (hp[vert & (count < 4)],
            "is a vertex with fewer than 3 coordinates (the file may be cut short)")]
    in_face = np.repeat(face, count) & ~first          # the face corners
    relative = False
    if in_face.any():
        ft = tok[in_face]
        c0, c1, c2 = a[ft], a[ft + 1], a[ft + 2]
        relative = bool((c0 == ord("-")).any())
        # a corner whose vertex index is 0 (or +0, -0): '0' then '/' or a separator
        zero = (c0 == ord("0")) & _CORNER_END[c1] | \
            ((c0 == ord("+")) | (c0 == ord("-"))) & (c1 == ord("0")) & _CORNER_END[c2]
        bad.append((ft[zero], "uses vertex index 0 (OBJ indices start at 1)"))
        if b"/" in chunk:
            # corners of one face in different forms (1/1/1 next to 2//1): trimesh made
            # the face a point. A corner's form: its slashes and whether two are
            # adjacent; corners from a comment's '#' on are not compared.
            statement = np.repeat(np.arange(len(heads)), count)     # of each token
            slash = a == ord("/")
            pairs = slash[:-1] & slash[1:]
            form = 3 * np.add.reduceat(slash, tok)[in_face] + \
                np.add.reduceat(np.append(pairs, False), tok)[in_face]
            hashes = np.cumsum(a[tok] == ord("#"))
            since = hashes - (hashes - (a[tok] == ord("#")))[heads][statement]
            ok = since[in_face] == 0
            same_face = statement[in_face][1:] == statement[in_face][:-1]
            mixed = ok[1:] & ok[:-1] & same_face & (form[1:] != form[:-1])
            bad.append((ft[1:][mixed], "mixes corner forms (v, v/vt, v//vn, v/vt/vn) in "
                                       "one face"))
    found = [(int(at[0]), what) for at, what in bad if len(at)]
    return (min(found) if found else None), skips, relative


# what may follow a text STL's endsolid line: whitespace, NULs and a DOS end-of-file
_STL_TRAILER = b" \t\r\n\x0b\x0c\x00\x1a"
STL_TAIL = 1 << 16


def _check_ascii_stl(path):
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
        if not head.lstrip().startswith(b"solid"):
            return
        # a binary STL may start with "solid" too: its length matches its count
        if size >= 84 and 84 + 50 * int.from_bytes(head[80:84], "little") == size:
            return
        tail, end = b"", size
        while end > 0 and not tail:          # past any amount of trailing whitespace
            start = max(0, end - STL_TAIL)
            f.seek(start)
            tail = f.read(end - start).rstrip(_STL_TRAILER)
            end = start
    last = re.split(rb"[\r\n]", tail)[-1].strip()
    if not last.lower().startswith(b"endsolid"):
        raise ValueError(f"mesh file {str(path)!r}: text STL without its closing "
                         f"'endsolid' (the file may be cut short; it ends in "
                         f"{last[-60:].decode('utf-8', 'replace')!r})")


def _check_ascii_ply(path, n_faces: int):
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        end = head.find(b"end_header")
        if not head.startswith(b"ply") or end < 0 or b"format ascii" not in head[:end]:
            return
        declared = [(m.group(1).decode("ascii"), int(m.group(2)))
                    for m in _PLY_ELEMENT.finditer(head[:end])]
        # trimesh reads one element a line, the lines as str.splitlines() cuts them
        # after the header's last line: a file cut short holds fewer (a quad mesh cut
        # with half its quads left still read as many triangles as its header's faces)
        f.seek(head.find(b"\n", end) + 1 if b"\n" in head[end:] else len(head))
        lines = len(f.read().decode("utf-8", "replace").splitlines())
    want = sum(count for _, count in declared)
    if lines < want:
        listed = ", ".join(f"{count} {name}" for name, count in declared)
        raise ValueError(f"mesh file {str(path)!r}: its header declares {listed} "
                         f"({want} lines), {lines} lines follow it (the file is cut short)")
    # trimesh cuts polygons into triangles, so a complete file never reads fewer (and a
    # file without faces, a point cloud, reads no vertices either: not checked)
    faces = dict(declared).get("face", 0)
    if n_faces < faces:
        raise ValueError(f"mesh file {str(path)!r}: its header declares {faces} faces, "
                         f"{n_faces} triangles were read (the file may be cut short inside a "
                         f"line, or have faces of fewer than 3 corners)")
