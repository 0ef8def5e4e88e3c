"""Checks of OBJ and PLY files before trimesh reads them, and the file's own vertex numbering.

trimesh reads OBJ and ASCII PLY data as number blocks, so a malformed line shifts or drops data
silently, or fails with a numpy message naming no line. These checks name the line instead, and
hand trimesh a tidied copy where it would misread a valid layout. They also warn about material
libraries and textures a file names but that are missing or unreadable.
"""
from __future__ import annotations

import io
import re
import warnings
from pathlib import Path

import numpy as np
from trimesh.exchange import ply as _ply

from meshup_nb.mesh.checks import MeshError

__all__ = ["check_obj", "check_ply", "check_side_files", "file_vertex_positions"]

_OBJ_COMMENT = re.compile(r"#.*")


def _obj_plainly_valid(lines: list[str]) -> bool:
    """The common case checked in bulk with numpy: no indentation or trailing comments, every v/vt/vn
    line of one width with numbers, every face of >= 3 corners of one form with positive indices in
    range. False sends the file to the line-by-line check (which names the line, or passes it)."""
    if any(line[:1] in (" ", "\t") for line in lines):
        return False
    counts = {}
    for key, (least, most) in (("v", (3, 7)), ("vt", (1, 3)), ("vn", (3, 3))):
        group = [line for line in lines if line.startswith(key + " ")]
        counts[key] = len(group)
        if not group:
            continue
        tokens = np.array(" ".join(group).split())
        width = len(tokens) // len(group)
        if len(tokens) % len(group) or not least <= width - 1 <= most or "#" in "".join(group):
            return False
        table = tokens.reshape(len(group), width)
        if (table[:, 0] != key).any() or (table[:, 1:] == key).any():
            return False
        try:
            table[:, 1:].astype(np.float64)
        except ValueError:
            return False
    faces = [line for line in lines if line.startswith("f ")]
    if not faces:
        return True
    tokens = np.array(" ".join(faces).split())
    starts = np.flatnonzero(tokens == "f")
    if len(starts) != len(faces) or np.diff(np.append(starts, len(tokens))).min() < 4 or "#" in "".join(faces):
        return False
    corners = tokens[tokens != "f"]
    if "/" in corners[0]:
        parts = [c.split("/") for c in corners.tolist()]
        width = len(parts[0])
        if width > 3 or any(len(p) != width for p in parts):
            return False
        table = np.array(parts)
    else:
        width, table = 1, corners[:, None]
    for column, key in zip(range(width), ("v", "vt", "vn")):
        cells = table[:, column]
        if (cells == "").all() and column > 0:
            continue
        try:
            index = cells.astype(np.int64)
        except ValueError:
            return False
        if index.min() < 1 or index.max() > counts[key]:
            return False
    return True


def check_obj(data: bytes, where: str) -> bytes | None:
    """Validate OBJ text line by line; returns a tidied copy when trimesh would misread the layout
    (indented lines, comments after data), else None. Raises MeshError naming the line."""
    lines = data.decode("utf-8", errors="replace").splitlines()
    if _obj_plainly_valid(lines):
        return None
    counts = {"v": 0, "vt": 0, "vn": 0}
    for line in lines:
        head = line.lstrip()[:3]
        for key in ("v ", "vt ", "vn "):
            if head.startswith(key) or head.startswith(key.strip() + "\t"):
                counts[key.strip()] += 1
    seen = {"v": 0, "vt": 0, "vn": 0}
    v_width = None
    tidy = False
    for number, line in enumerate(lines, start=1):
        stripped = _OBJ_COMMENT.sub("", line).strip()
        if stripped != line.rstrip("\r\n") and stripped:
            tidy = True
        if not stripped:
            continue
        key, *tokens = stripped.split()
        if key in ("v", "vt", "vn"):
            least, most = {"v": (3, 7), "vt": (1, 3), "vn": (3, 3)}[key]
            for t in tokens:
                try:
                    float(t)
                except ValueError:
                    hint = " (a decimal comma? OBJ uses '.')" if "," in t else ""
                    raise MeshError(f"{where}: line {number} {line.strip()!r}: {t!r} is not a number{hint}") from None
            if not least <= len(tokens) <= most:
                raise MeshError(
                    f"{where}: line {number} {line.strip()!r}: a '{key}' line needs {least}"
                    f"{'' if least == most else f'..{most}'} numbers, got {len(tokens)}"
                )
            if key == "v":
                if v_width is not None and len(tokens) != v_width:
                    raise MeshError(
                        f"{where}: line {number} {line.strip()!r}: {len(tokens)} numbers where the earlier "
                        f"vertex lines have {v_width}; give every vertex the same fields"
                    )
                v_width = len(tokens)
            seen[key] += 1
        elif key == "f":
            if len(tokens) < 3:
                raise MeshError(
                    f"{where}: line {number} {line.strip()!r}: a face needs at least 3 vertices, got "
                    f"{len(tokens)}; remove the line or complete the face"
                )
            forms = {tuple(bool(part) for part in t.split("/")) for t in tokens}
            if len(forms) > 1:
                raise MeshError(
                    f"{where}: line {number} {line.strip()!r}: the corners mix index forms (v, v/vt, v//vn, "
                    "v/vt/vn); give every corner of a face the same form"
                )
            for t in tokens:
                parts = t.split("/")
                if len(parts) > 3 or not parts[0]:
                    raise MeshError(f"{where}: line {number} {line.strip()!r}: {t!r} is not a face corner (v[/vt[/vn]])")
                for part, what in zip(parts, ("v", "vt", "vn")):
                    if not part:
                        continue
                    try:
                        index = int(part)
                    except ValueError:
                        raise MeshError(
                            f"{where}: line {number} {line.strip()!r}: {part!r} is not an integer index"
                        ) from None
                    label = {"v": "vertex", "vt": "texture coordinate", "vn": "normal"}[what]
                    if index == 0:
                        raise MeshError(
                            f"{where}: line {number} {line.strip()!r}: {label} index 0; OBJ indices start at 1 "
                            "(negative ones count back from the latest)"
                        )
                    # positive indices may point ahead (trimesh reads all vertices first); negative
                    # ones count back from the vertices seen so far
                    total = counts[what] if index > 0 else seen[what]
                    if abs(index) > total:
                        raise MeshError(
                            f"{where}: line {number} {line.strip()!r}: {label} index {index} but the file has "
                            f"{counts[what]} {what} line(s)"
                            + (f" ({seen[what]} before this line)" if index < 0 else f" (valid 1..{counts[what]})")
                        )
    if not tidy:
        return None
    return "\n".join(_OBJ_COMMENT.sub("", line).strip() for line in lines).encode()


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def check_ply(data: bytes, where: str) -> bytes | None:
    """Check that the PLY data holds exactly the elements its header declares (ASCII and binary).

    Raises MeshError naming the counts for a truncated file, data left over, or a line whose number
    of values does not fit its element; and for a file of edges only. A header this cannot parse is
    left to trimesh (which then reports it unreadable). Returns an ASCII copy of a binary file whose
    faces have different lengths (trimesh's binary reader assumes one), else None."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return None
    body_start = data.find(b"\n", end)
    body_start = len(data) if body_start < 0 else body_start + 1
    fmt, elements = None, []  # elements: [name, count, [(kind, types...)]]
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append(("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            elif words[0] == "property":
                elements[-1][2].append(("scalar", _PLY_TYPES[words[1]]))
        except (IndexError, KeyError, ValueError):
            return None
    declared = "element counts " + ", ".join(f"{name} {count}" for name, count, _ in elements)
    faces = sum(count for name, count, _ in elements if name == "face")
    edges = sum(count for name, count, _ in elements if name == "edge")
    if edges and not faces:
        raise MeshError(
            f"{where}: holds {edges} edges and no faces (a wireframe; header {declared}); MeshUp deforms "
            "surfaces, export the mesh with its faces"
        )
    if fmt == "ascii":
        _check_ply_ascii(data[body_start:], elements, declared, data[:body_start].count(b"\n"), where)
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        if not _check_ply_binary(data[body_start:], elements, declared, order, where):
            return _binary_ply_as_ascii(data[:body_start], data[body_start:], elements, order)
    return None


def _check_ply_ascii(body: bytes, elements, declared: str, header_lines: int, where: str) -> None:
    lines = [(n, line.split()) for n, line in enumerate(body.decode("ascii", errors="replace").splitlines(),
                                                       start=header_lines + 1) if line.strip()]
    expected = sum(count for _, count, _ in elements)
    if len(lines) != expected:
        what = "truncated: the data ends early" if len(lines) < expected else "the header's counts disagree with the data"
        raise MeshError(
            f"{where}: {what}: the header declares {declared} ({expected} data lines) but the file has "
            f"{len(lines)}; fix the element counts in the header or re-export the file"
        )
    at = 0
    for name, count, props in elements:
        for k in range(count):
            number, values = lines[at + k]
            need = 0
            for prop in props:
                if prop[0] == "list":
                    length = values[need] if need < len(values) else "nothing"
                    if not (isinstance(length, str) and length.isdigit()):
                        raise MeshError(
                            f"{where}: line {number} ({name} {k + 1} of {count}): the list length is {length!r}, "
                            f"not a count; the header's {declared} disagree with the data"
                        )
                    if name == "face" and int(length) < 3:
                        raise MeshError(
                            f"{where}: line {number} (face {k + 1} of {count}) has {length} corner(s), a face needs "
                            f"at least 3: the header's {declared} disagree with the data, or the file holds faces "
                            "of 1-2 vertices"
                        )
                    need += int(length)
                need += 1
            if need != len(values):
                raise MeshError(
                    f"{where}: line {number} ({name} {k + 1} of {count}) has {len(values)} values where its "
                    f"element takes {need}; the header's {declared} disagree with the data"
                )
        at += count


def _check_ply_binary(body: bytes, elements, declared: str, order: str, where: str) -> bool:
    """Raise MeshError unless the data has the declared size and every face at least 3 corners;
    returns whether every list element has rows of one length, the only layout trimesh's binary
    reader reads correctly."""
    at, uniform = 0, True
    for name, count, props in elements:
        if all(p[0] == "scalar" for p in props):
            at += count * sum(np.dtype(p[1]).itemsize for p in props)
        else:
            at, same, short = _walk_ply_lists(body, at, count, props, order, 3 if name == "face" else 0)
            uniform &= same
            if short is not None and at <= len(body):
                raise MeshError(
                    f"{where}: face {short[0] + 1} of {count} has {short[1]} corner(s), a face needs at least 3: "
                    f"the header's {declared} disagree with the data, or the file holds faces of 1-2 vertices"
                )
        if at > len(body):
            raise MeshError(
                f"{where}: truncated: the header declares {declared} but the data ends inside the "
                f"{name} element ({len(body)} bytes of data); re-export the file"
            )
    extra = body[at:]
    if extra:  # trimesh's reader, too, wants the exact size
        raise MeshError(
            f"{where}: the header's counts disagree with the data: {len(extra)} bytes are left after the "
            f"elements the header declares ({declared}); fix the element counts or re-export the file"
        )
    return uniform


def _walk_ply_lists(body, at, count, props, order, min_items) -> tuple[int, bool, tuple | None]:
    """(byte offset after ``count`` rows of an element with list properties, whether all rows have
    one length, (row, length) of the first list shorter than ``min_items`` or None); the offset is
    past the end when the data runs out."""
    sizes = [(p[0], np.dtype(order + p[1]), None if p[0] == "scalar" else np.dtype(order + p[2])) for p in props]
    if len(sizes) == 1 and count:  # the usual face element: try rows of one length first
        _, count_t, item_t = sizes[0]
        if at + count_t.itemsize <= len(body):
            first = int(np.frombuffer(body, count_t, 1, at)[0])
            row = count_t.itemsize + first * item_t.itemsize
            if first >= min_items and at + row * count <= len(body):
                lengths = np.ndarray((count,), count_t, body, at, (row,))
                if (lengths == first).all():
                    return at + row * count, True, None
    short = None
    for k in range(count):
        for kind, t, item in sizes:
            if kind == "scalar":
                at += t.itemsize
                continue
            if at + t.itemsize > len(body):
                return len(body) + 1, False, short
            n = int(np.frombuffer(body, t, 1, at)[0])
            if n < min_items and short is None:
                short = (k, n)
            at += t.itemsize + n * item.itemsize
    return at, False, short


def _binary_ply_as_ascii(header: bytes, body: bytes, elements, order: str) -> bytes:
    """The same PLY in ASCII (float32 values written exactly), for trimesh to read mixed-length faces."""
    lines, at = [], 0
    for _, count, props in elements:
        for _ in range(count):
            row = []
            for prop in props:
                t = np.dtype(order + prop[1])
                value = np.frombuffer(body, t, 1, at)[0]
                at += t.itemsize
                if prop[0] == "scalar":
                    row.append(repr(float(value)) if t.kind == "f" else str(int(value)))
                    continue
                item, n = np.dtype(order + prop[2]), int(value)
                items = np.frombuffer(body, item, n, at)
                at += n * item.itemsize
                row += [str(n)] + [repr(float(v)) if item.kind == "f" else str(int(v)) for v in items]
            lines.append(" ".join(row))
    header = re.sub(rb"format binary_(little|big)_endian", b"format ascii", header)
    return header + "\n".join(lines).encode() + b"\n"



def file_vertex_positions(data: bytes, ext: str) -> np.ndarray | None:
    """(K,3) the file's own vertex records in file order for OBJ and PLY, whose vertices trimesh
    splits at UV seams and drops when no face uses them; None for the other formats."""
    if ext == ".obj":
        rows = [line.split()[1:4] for line in _OBJ_COMMENT.sub("", data.decode("utf-8", errors="replace")).splitlines()
                if line.lstrip().startswith(("v ", "v\t"))]
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    if ext == ".ply":
        stream = io.BytesIO(data)
        try:
            elements, is_ascii, _ = _ply._parse_header(stream)
            (_ply._ply_ascii if is_ascii else _ply._ply_binary)(elements, stream)
            columns = elements["vertex"]["data"]
            return np.column_stack([np.asarray(columns[c], dtype=np.float64).reshape(-1) for c in "xyz"])
        except Exception:  # a layout trimesh reads in another way: its own order stands
            return None
    return None


def check_side_files(data: bytes, ext: str, path: Path, where: str) -> set:
    """Warn about each material library or texture the file names that is missing or unreadable
    (trimesh drops these without a word, or puts a made-up image in place of the material).
    Returns what was lost: {"material"} when a material library is missing, {"texture"} for a
    texture alone, empty when everything is there."""
    from PIL import Image

    lost = set()
    folder = path.parent

    def texture(name: str, named_in: str) -> None:
        file = folder / name
        try:
            with Image.open(file) as image:
                image.load()  # a truncated file opens lazily and fails only here
        except FileNotFoundError:
            problem = "is missing"
        except Exception as exc:  # PIL raises many types for a damaged image
            problem = f"is unreadable ({type(exc).__name__}: {exc})"
        else:
            return
        lost.add("texture")
        warnings.warn(f"{where}: the texture {file} ({named_in}) {problem}: the mesh loads with its UVs but no "
                      "texture, and is written back without one; put the image there or fix the reference",
                      stacklevel=5)

    if ext == ".obj":
        text = data.decode("utf-8", errors="replace")
        found = re.search(r"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", text, flags=re.M)
        if found is None:  # trimesh reads the first mtllib only
            return lost
        library = folder / found.group(1)
        try:
            mtl = library.read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            problem = "is missing" if isinstance(exc, FileNotFoundError) else f"is unreadable ({exc.strerror})"
            warnings.warn(f"{where}: its material library {library} (mtllib) {problem}: the mesh loads with its "
                          "UVs but no material or texture, and is written back with a plain material; put the "
                          ".mtl file beside it", stacklevel=4)
            return {"material"}
        for line in mtl.splitlines():
            words = line.split(None, 1)
            if len(words) == 2 and words[0].lower() == "map_kd":
                texture(words[1].strip(), f"map_Kd in {library.name}")
    elif ext == ".ply":
        header = data[:data.find(b"end_header")].decode("ascii", errors="replace")
        found = re.search(r"^comment TextureFile (.+?)\s*$", header, flags=re.M)
        if found is not None:
            texture(found.group(1), "the header's TextureFile comment")
    return lost

