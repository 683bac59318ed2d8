"""Point-cloud files through maintained libraries, every attribute carried through.

Formats: PLY (ASCII and binary, plyfile), XYZ / TXT / PTS / CSV (numeric columns, x y z first;
rpca_torch.data.text), NPY / NPZ (numpy), LAS / LAZ (laspy, the optional extra ``rpca-torch[las]``).

:func:`read_cloud` returns a :class:`PointCloudFile`: the coordinates as float64 plus whatever the
file holds besides; :func:`write_cloud` writes it back with new coordinates (and optionally
normals), every other attribute unchanged, or converts it to another format with its per-point
attributes (rpca_torch.data.convert). Coordinates stored as integers are rounded, and a value
outside the integer type's range is refused, never wrapped. Writing goes to a temporary file in
the target's folder (created with the umask's permissions) that is renamed into place, so an
interrupted write never leaves a partial file under the target's name; a killed process's
temporary is removed by :func:`remove_stale_temporaries`.
"""

from __future__ import annotations

import os
import re
import secrets
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from .text import TextTableError, read_table, write_table

PathLike = str | Path
FORMATS = {
    ".ply": "ply",
    ".xyz": "text",
    ".txt": "text",
    ".csv": "text",
    ".pts": "text",
    ".npy": "npy",
    ".npz": "npz",
    ".las": "las",
    ".laz": "las",
}
NORMAL_NAMES = ("nx", "ny", "nz")
# Bytes of the target's name kept in its temporary's name: with ".XXXXXXXX.tmp" and the
# extension, the temporary fits the 255-byte limit of common file systems.
_TEMPORARY_NAME_BYTES = 200


class CloudFileError(ValueError):
    """A file that cannot be read, or data that cannot be written, as a point cloud; the message says why."""


@dataclass
class PointCloudFile:
    """A point cloud as read from a file.

    points: (N, 3) float64 coordinates (LAS: scaled, in the file's units).
    normals: (N, 3) or None, where the file has them.
    source: what the writer needs to write the same kind of file back (a PlySource, the text
        table, the NPY array, the NPZ arrays, the LAS data); opaque to callers.
    """

    points: np.ndarray
    normals: np.ndarray | None
    kind: str
    source: Any = field(repr=False, default=None)


def read_cloud(path: PathLike, allow_empty: bool = False) -> PointCloudFile:
    """Read a point-cloud file; raise :class:`CloudFileError` naming the problem.

    A file without points is refused unless ``allow_empty`` (a seamless survey's empty tile).
    """
    path = Path(path)
    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise CloudFileError(f"unsupported extension {path.suffix!r} (supported: {', '.join(sorted(FORMATS))})")
    try:
        cloud = _READERS[kind](path)
    except CloudFileError:
        raise
    except Exception as error:  # a library's own parse error: report it, do not crash the run
        raise CloudFileError(f"cannot read {kind} data: {type(error).__name__}: {error}") from error
    if cloud.points.ndim != 2 or cloud.points.shape[1] != 3:
        raise CloudFileError(f"expected 3 coordinates per point, got an array of shape {cloud.points.shape}")
    if len(cloud.points) == 0 and not allow_empty:
        raise CloudFileError("the file holds no points")
    bad = int((~np.isfinite(cloud.points)).any(1).sum())
    if bad:
        raise CloudFileError(f"{bad} point(s) have NaN or infinite coordinates")
    return cloud


def write_cloud(path: PathLike, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Write a cloud with new points (and normals), atomically.

    Write ``cloud`` with new points (N, 3) (and normals (N, 3) if given) to ``path``, in the
    format its extension names, atomically. Another format than the cloud's gets its per-point
    attributes too, or a :class:`CloudFileError` saying which one it cannot hold.
    """
    from .convert import needs_conversion, write_converted  # convert.py builds on this module

    path = Path(path)
    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise ValueError(f"unsupported output extension {path.suffix!r}")
    points = np.asarray(points, dtype=np.float64)
    if not np.isfinite(points).all():
        raise CloudFileError("refusing to write non-finite coordinates")
    with replaced_atomically(path) as temporary:
        if needs_conversion(cloud, path):
            write_converted(temporary, cloud, points, normals)
        else:
            _WRITERS[kind](temporary, cloud, points, normals)


def _temporary_prefix(path: Path) -> str:
    return os.fsdecode(os.fsencode("." + path.name)[:_TEMPORARY_NAME_BYTES])


@contextmanager
def replaced_atomically(path: Path) -> Iterator[Path]:
    """A new temporary beside ``path`` to write; renamed to ``path`` when the block ends, removed if it raises.

    The folder is created where missing. Every file the package writes goes this way (outputs,
    previews, a survey's work files), so no reader sees a partial file under ``path``.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = create_temporary(path)
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def create_temporary(path: Path) -> Path:
    """A new empty file beside ``path``, mode 0666 less the umask (mkstemp's would be 0600)."""
    while True:
        temporary = path.parent / f"{_temporary_prefix(path)}.{secrets.token_hex(4)}.tmp{path.suffix}"
        try:
            os.close(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return temporary
        except FileExistsError:
            continue


_TEMPORARY_NAME = re.compile(r"(.*)\.[A-Za-z0-9_]{8}\.tmp(\.[^.]*)?")


def remove_stale_temporaries(paths: Sequence[PathLike]) -> list[Path]:
    """Remove the temporaries that killed writes of ``paths`` left beside them; return them.

    Each folder is listed once, however many of the paths it holds.
    """
    wanted: dict[Path, set] = {}
    for path in map(Path, paths):
        wanted.setdefault(path.parent, set()).add((_temporary_prefix(path), path.suffix))
    stale = []
    for folder, names in wanted.items():
        try:
            entries = os.listdir(folder)
        except OSError:
            continue
        for entry in entries:
            match = _TEMPORARY_NAME.fullmatch(entry)
            if match and (match.group(1), match.group(2) or "") in names:
                stale.append(folder / entry)
    for temporary in stale:
        temporary.unlink(missing_ok=True)
    return stale


def store(values: np.ndarray, dtype: np.dtype, what: str = "coordinates") -> np.ndarray:
    """Convert values to a file's dtype without wrapping or overflow.

    ``values`` as ``dtype`` for a file: integers rounded, and refused (never wrapped) outside
    the type's range; floats refused where they overflow it.
    """
    dtype = np.dtype(dtype)
    if dtype.kind in "iu":
        rounded = np.rint(values)
        info = np.iinfo(dtype)
        if rounded.size and (rounded.min() < info.min or rounded.max() > info.max):
            raise CloudFileError(
                f"the denoised {what} span [{rounded.min():g}, {rounded.max():g}], outside the range "
                f"[{info.min}, {info.max}] of the file's {dtype} values; write a float format (--format ply or npz)"
            )
        return rounded.astype(dtype)
    if dtype.kind == "f":
        cast = values.astype(dtype)
        if not np.isfinite(cast).all():
            raise CloudFileError(f"the denoised {what} overflow the file's {dtype} values")
        return cast
    return values


# PLY -------------------------------------------------------------------------------------------


@dataclass
class PlySource:
    """A PLY file as read, with an ASCII file's body lines.

    A PLY file as read: plyfile's data and, for an ASCII file, its body lines (bytes, line
    endings included), so that writing it back changes only the coordinates' text.
    """

    data: PlyData
    ascii_lines: list[bytes] | None = None


def _read_ply(path: Path) -> PointCloudFile:
    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise CloudFileError("the PLY file has no 'vertex' element")
    vertex = ply["vertex"].data
    missing = [c for c in "xyz" if c not in vertex.dtype.names]
    if missing:
        raise CloudFileError(f"the PLY vertices lack {', '.join(missing)}")
    points = np.stack([vertex[c].astype(np.float64) for c in "xyz"], 1)
    normals = (
        np.stack([vertex[c].astype(np.float64) for c in NORMAL_NAMES], 1)
        if set(NORMAL_NAMES) <= set(vertex.dtype.names)
        else None
    )
    return PointCloudFile(
        points, normals, "ply", PlySource(ply, path.read_bytes().splitlines(keepends=True) if ply.text else None)
    )


def _write_ply(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None) -> None:
    if cloud.source.ascii_lines is not None and _write_ascii_in_place(path, cloud.source, points, normals):
        return
    ply = cloud.source.data
    vertex = ply["vertex"].data.copy()
    elements = [e for e in ply.elements if e.name != "vertex"]
    if normals is not None and not set(NORMAL_NAMES) <= set(vertex.dtype.names):
        grown = np.empty(len(vertex), dtype=vertex.dtype.descr + [(c, "<f4") for c in NORMAL_NAMES])
        for name in vertex.dtype.names:
            grown[name] = vertex[name]
        vertex = grown
    for i, c in enumerate("xyz"):
        vertex[c] = store(points[:, i], vertex.dtype[c])
    if normals is not None:
        for i, c in enumerate(NORMAL_NAMES):
            vertex[c] = store(normals[:, i], vertex.dtype[c], "normals")
    out = PlyData(
        [PlyElement.describe(vertex, "vertex")] + elements,
        text=ply.text,
        byte_order=ply.byte_order,
        comments=list(ply.comments),
        obj_info=list(ply.obj_info),
    )
    out.write(str(path))


def _write_ascii_in_place(path: Path, source: PlySource, points: np.ndarray, normals: np.ndarray | None) -> bool:
    """Write an ASCII PLY changing only the text of the coordinates (and normals).

    Write an ASCII PLY with only the text of x y z (and of existing nx ny nz) changed, each
    value printed as the shortest text of its property's type; False where the layout is not the
    plain one line per element that this needs (the caller then writes through plyfile).
    """
    ply, lines = source.data, source.ascii_lines
    header = next((i + 1 for i, line in enumerate(lines) if line.strip() == b"end_header"), None)
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    if header is None or vertex.data.dtype.hasobject or (normals is not None and not set(NORMAL_NAMES) <= set(names)):
        return False
    start = header + sum(e.count for e in ply.elements[: [e.name for e in ply.elements].index("vertex")])
    rows = lines[start : start + vertex.count]
    if len(rows) != vertex.count:
        return False
    columns = {names.index(c): store(points[:, i], vertex.data.dtype[c]) for i, c in enumerate("xyz")}
    if normals is not None:
        columns.update(
            {names.index(c): store(normals[:, i], vertex.data.dtype[c], "normals") for i, c in enumerate(NORMAL_NAMES)}
        )
    out = list(lines)
    for row, line in enumerate(rows):
        spans = [m.span() for m in re.finditer(rb"\S+", line)]
        if len(spans) != len(names):
            return False
        pieces, end = [], 0
        for column, (a, b) in enumerate(spans):
            if column in columns:
                pieces += [line[end:a], str(columns[column][row]).encode()]
                end = b
        out[start + row] = b"".join(pieces) + line[end:]
    with open(path, "wb") as f:
        f.writelines(out)
    return True


# Text tables (rpca_torch.data.text) -------------------------------------------------------------


def _read_text(path: Path) -> PointCloudFile:
    try:
        points, normals, table = read_table(path)
    except TextTableError as error:
        raise CloudFileError(str(error)) from None
    return PointCloudFile(points, normals, "text", table)


def _write_text(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None) -> None:
    write_table(path, cloud.source, points, normals)


# NumPy -----------------------------------------------------------------------------------------

_NPZ_KEYS = ("points", "pos", "xyz", "coords", "vertices")


def _read_npy(path: Path) -> PointCloudFile:
    _check_magic(path, b"\x93NUMPY", "a NumPy .npy file")
    array = np.load(path, allow_pickle=False)
    if array.ndim != 2 or array.shape[1] < 3:
        raise CloudFileError(f"expected an (N, >=3) array, got shape {array.shape}")
    _check_real(array.dtype)
    return PointCloudFile(array[:, :3].astype(np.float64), None, "npy", array)


def _check_real(dtype: np.dtype) -> None:
    if dtype.kind in "cb":
        raise CloudFileError(f"coordinates must be real numbers, got a {dtype} array")


def _write_npy(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None) -> None:
    """An NPY array with new points, and normals as three more columns.

    Columns 4 on unchanged; normals appended as three more columns (an NPY names no columns,
    so none is taken for normals), an integer array becoming float64 to hold them.
    """
    array = cloud.source
    if normals is not None and array.dtype.kind in "iu":
        array = array.astype(np.float64)
    else:
        array = array.copy()
    array[:, :3] = store(points, array.dtype)
    if normals is not None:
        array = np.concatenate([array, store(normals, array.dtype, "normals")], 1)
    with open(path, "wb") as f:
        np.save(f, array)


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    with open(path, "rb") as f:
        if f.read(len(magic)) != magic:
            raise CloudFileError(f"not {what}: it does not start with the format's signature")


def _read_npz(path: Path) -> PointCloudFile:
    _check_magic(path, b"PK", "a NumPy .npz archive (a zip file)")
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    key = next((k for k in _NPZ_KEYS if k in arrays), None)
    if key is None:
        raise CloudFileError(
            f"no points array in the archive: expected one of {', '.join(_NPZ_KEYS)}, found "
            f"{', '.join(arrays) or 'none'}"
        )
    points = arrays[key]
    if points.ndim != 2 or points.shape[1] < 3:
        raise CloudFileError(f"'{key}' must be (N, >=3), got shape {points.shape}")
    _check_real(points.dtype)
    normals = arrays.get("normals")
    normals = normals.astype(np.float64) if normals is not None and normals.shape == (len(points), 3) else None
    return PointCloudFile(points[:, :3].astype(np.float64), normals, "npz", (key, arrays))


def _write_npz(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None) -> None:
    key, arrays = cloud.source
    arrays = dict(arrays)
    original = arrays[key]
    updated = original.copy()
    updated[:, :3] = store(points, original.dtype)
    arrays[key] = updated
    if normals is not None:
        existing = arrays.get("normals")
        if existing is not None and existing.shape != (len(points), 3):
            raise CloudFileError(
                f"the archive's 'normals' array has shape {existing.shape}, not one normal per point; refusing to "
                "replace it"
            )
        arrays["normals"] = normals.astype(original.dtype if original.dtype.kind == "f" else np.float64)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


# LAS / LAZ -------------------------------------------------------------------------------------


def _read_las(path: Path) -> PointCloudFile:
    try:
        import laspy
    except ImportError:
        raise CloudFileError("LAS/LAZ needs laspy: pip install 'rpca-torch[las]'") from None
    las = laspy.read(str(path))
    points = np.stack(
        [np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64), np.asarray(las.z, dtype=np.float64)],
        1,
    )
    names = set(las.point_format.dimension_names)
    normals = (
        np.stack([np.asarray(las[c], dtype=np.float64) for c in NORMAL_NAMES], 1)
        if set(NORMAL_NAMES) <= names
        else None
    )
    return PointCloudFile(points, normals, "las", las)


def _write_las(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None) -> None:
    import laspy

    las = laspy.LasData(cloud.source.header.copy(), points=cloud.source.points.copy())
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]  # quantised to the header's scale and offset
    if normals is not None:
        add_las_normals(las, normals)
    las.write(str(path))


def add_las_normals(las, normals: np.ndarray) -> None:
    """Set (adding where missing) the float32 extra dimensions nx ny nz of ``las``."""
    import laspy

    if not set(NORMAL_NAMES) <= set(las.point_format.dimension_names):
        las.add_extra_dims([laspy.ExtraBytesParams(name=c, type=np.float32) for c in NORMAL_NAMES])
    for i, c in enumerate(NORMAL_NAMES):
        las[c] = normals[:, i].astype(np.float32)


_READERS = {"ply": _read_ply, "text": _read_text, "npy": _read_npy, "npz": _read_npz, "las": _read_las}
_WRITERS = {"ply": _write_ply, "text": _write_text, "npy": _write_npy, "npz": _write_npz, "las": _write_las}


# Small helpers kept for the demo and the tests ---------------------------------------------------


def save_ply(path: PathLike, points: torch.Tensor, normals: torch.Tensor | None = None, binary: bool = True) -> None:
    """Write points (N, 3) and optional normals (N, 3) as a new PLY file (binary unless ``binary=False``)."""
    coordinates = points.detach().cpu().double().numpy()
    vertex = np.empty(len(coordinates), dtype=[(c, "<f8") for c in "xyz"])
    cloud = PointCloudFile(
        coordinates, None, "ply", PlySource(PlyData([PlyElement.describe(vertex, "vertex")], text=not binary))
    )
    write_cloud(path, cloud, cloud.points, None if normals is None else normals.detach().cpu().double().numpy())


def load_points(path: PathLike) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Points (N, 3) float64 and normals (N, 3) or None from any supported file."""
    cloud = read_cloud(path)
    normals = None if cloud.normals is None else torch.as_tensor(cloud.normals)
    return torch.as_tensor(cloud.points), normals
