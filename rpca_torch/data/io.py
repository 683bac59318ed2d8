"""Point-cloud files through maintained libraries, every attribute carried through.

Formats: PLY (ASCII and binary, plyfile), XYZ / TXT / CSV (numeric columns, x y z first),
NPY / NPZ (numpy), LAS / LAZ (laspy, the optional extra ``rpca-torch[las]``).

:func:`read_cloud` returns a :class:`PointCloudFile`: the coordinates as float64 plus whatever the
file holds besides; :func:`write_cloud` writes it back with new coordinates (and optionally
normals), every other attribute unchanged. Writing goes to a temporary file in the target's folder
that is renamed into place, so an interrupted write never leaves a partial file.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional, Tuple, Union

import numpy as np
import torch
from plyfile import PlyData, PlyElement

PathLike = Union[str, Path]
FORMATS = {".ply": "ply", ".xyz": "text", ".txt": "text", ".csv": "text", ".pts": "text", ".npy": "npy", ".npz": "npz", ".las": "las", ".laz": "las"}


class CloudFileError(ValueError):
    """A file that cannot be read as a point cloud; the message says why."""


@dataclass
class PointCloudFile:
    """A point cloud as read from a file.

    points: (N, 3) float64 coordinates (LAS: scaled, in the file's units).
    normals: (N, 3) or None, where the file has them.
    source: what the writer needs to write the same kind of file back (the PLY data, the text
        table and header, the NPZ arrays, the LAS data); opaque to callers.
    """

    points: np.ndarray
    normals: Optional[np.ndarray]
    kind: str
    source: Any = field(repr=False, default=None)


def read_cloud(path: PathLike) -> PointCloudFile:
    """Read a point-cloud file; raise :class:`CloudFileError` naming the problem."""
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
    if len(cloud.points) == 0:
        raise CloudFileError("the file holds no points")
    bad = int((~np.isfinite(cloud.points)).any(1).sum())
    if bad:
        raise CloudFileError(f"{bad} point(s) have NaN or infinite coordinates")
    return cloud


def write_cloud(path: PathLike, cloud: PointCloudFile, points: np.ndarray, normals: Optional[np.ndarray] = None) -> None:
    """Write ``cloud`` with new points (N, 3) (and normals (N, 3) if given) to ``path``, in the
    format its extension names, atomically. Converting between kinds keeps the coordinates and
    normals (attributes only carry over within a kind)."""
    path = Path(path)
    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise ValueError(f"unsupported output extension {path.suffix!r}")
    if kind != cloud.kind:
        cloud = PointCloudFile(cloud.points, cloud.normals, kind)  # a bare cloud of the new kind
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(handle)
    try:
        _WRITERS[kind](Path(temporary), cloud, np.asarray(points, dtype=np.float64), normals)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


# PLY -------------------------------------------------------------------------------------------

def _read_ply(path: Path) -> PointCloudFile:
    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise CloudFileError("the PLY file has no 'vertex' element")
    vertex = ply["vertex"].data
    missing = [c for c in "xyz" if c not in vertex.dtype.names]
    if missing:
        raise CloudFileError(f"the PLY vertices lack {', '.join(missing)}")
    points = np.stack([vertex[c].astype(np.float64) for c in "xyz"], 1)
    normals = np.stack([vertex[c].astype(np.float64) for c in ("nx", "ny", "nz")], 1) if {"nx", "ny", "nz"} <= set(vertex.dtype.names) else None
    return PointCloudFile(points, normals, "ply", ply)


def _write_ply(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: Optional[np.ndarray]) -> None:
    ply: Optional[PlyData] = cloud.source
    if ply is None:
        vertex = np.empty(len(points), dtype=[(c, "<f8") for c in "xyz"])
        elements, text, byte_order, comments = [], False, "<", []
    else:
        vertex = ply["vertex"].data.copy()
        elements = [e for e in ply.elements if e.name != "vertex"]
        text, byte_order, comments = ply.text, ply.byte_order, list(ply.comments)
    if normals is not None and not {"nx", "ny", "nz"} <= set(vertex.dtype.names):
        grown = np.empty(len(vertex), dtype=vertex.dtype.descr + [(c, "<f4") for c in ("nx", "ny", "nz")])
        for name in vertex.dtype.names:
            grown[name] = vertex[name]
        vertex = grown
    for i, c in enumerate("xyz"):
        vertex[c] = points[:, i]
    if normals is not None:
        for i, c in enumerate(("nx", "ny", "nz")):
            vertex[c] = normals[:, i]
    out = PlyData([PlyElement.describe(vertex, "vertex")] + elements, text=text, byte_order=byte_order, comments=comments)
    out.write(str(path))


# Text tables -----------------------------------------------------------------------------------

@dataclass
class _TextTable:
    header: list  # lines before the data (comments, a column-name row), written back as they were
    rows: list  # the data rows as lists of strings; columns beyond x y z are kept as text
    delimiter: Optional[str]  # None: white space
    separator: str = " "  # what joins the columns when writing: the input's own (",", tab or space)


def _read_text(path: Path) -> PointCloudFile:
    delimiter = "," if path.suffix.lower() == ".csv" else None
    header, rows = [], []
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            stripped = line.strip()
            if not stripped:
                continue
            fields = [v.strip() for v in stripped.split(delimiter)]
            if not rows and (stripped.startswith(("#", "//")) or not _is_number(fields[0])):
                header.append(line.rstrip("\n"))
                continue
            if not rows:
                first_line = line
            if len(fields) < 3:
                raise CloudFileError(f"line {number} has {len(fields)} column(s), at least 3 (x y z) are needed")
            if rows and len(fields) != len(rows[0]):
                raise CloudFileError(f"line {number} has {len(fields)} columns, the first data line {len(rows[0])}")
            rows.append(fields)
    if not rows:
        raise CloudFileError("the file holds no points")
    try:
        points = np.array([[float(v) for v in r[:3]] for r in rows])
    except ValueError as error:
        raise CloudFileError(f"non-numeric coordinate: {error}") from None
    separator = delimiter or ("\t" if "\t" in first_line else " ")
    return PointCloudFile(points, _text_normals(rows, _names(header, delimiter)), "text", _TextTable(header, rows, delimiter, separator))


def _text_normals(rows: list, names: list) -> Optional[np.ndarray]:
    """Columns 4-6 as normals: when the header names them nx ny nz, or, without names, when they
    are unit vectors (x y z nx ny nz files); never colours or other attributes."""
    if len(rows[0]) < 6 or (names and names[3:6] != ["nx", "ny", "nz"]):
        return None
    try:
        normals = np.array([[float(v) for v in r[3:6]] for r in rows])
    except ValueError:
        return None
    if not names and not np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3):
        return None
    return normals


def _names(header: list, delimiter: Optional[str]) -> list:
    """Column names from a header row such as 'x,y,z,nx,ny,nz,intensity' (lower case), or []."""
    for line in reversed(header):
        names = [n.strip().lstrip("#").strip().lower() for n in line.split(delimiter)]
        if names and names[0] in ("x", "//x", "#x"):
            return [n.lstrip("/#") for n in names]
    return []


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _write_text(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: Optional[np.ndarray]) -> None:
    table: Optional[_TextTable] = cloud.source
    if table is None:
        separator = "," if path.suffix.lower() == ".csv" else " "
        table = _TextTable([], [[] for _ in range(len(points))], separator.strip() or None, separator)
    sep = table.separator
    has_normals = cloud.normals is not None and table.rows and len(table.rows[0]) >= 6
    with open(path, "w", encoding="utf-8") as f:
        for line in table.header:
            f.write(line + "\n")
        for i, row in enumerate(table.rows):
            coords = [repr(float(v)) for v in points[i]]
            rest = row[3:]
            if normals is not None:
                n = [repr(float(v)) for v in normals[i]]
                rest = n + rest[3:] if has_normals else rest + n
            f.write(sep.join(coords + rest) + "\n")


# NumPy -----------------------------------------------------------------------------------------

_NPZ_KEYS = ("points", "pos", "xyz", "coords", "vertices")


def _read_npy(path: Path) -> PointCloudFile:
    array = np.load(path, allow_pickle=False)
    if array.ndim != 2 or array.shape[1] < 3:
        raise CloudFileError(f"expected an (N, >=3) array, got shape {array.shape}")
    normals = array[:, 3:6].astype(np.float64) if array.shape[1] >= 6 else None
    return PointCloudFile(array[:, :3].astype(np.float64), normals, "npy", array)


def _write_npy(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: Optional[np.ndarray]) -> None:
    array = cloud.source
    if array is None:
        array = points.copy()
    else:
        array = array.copy()
        array[:, :3] = points
    if normals is not None:
        if array.shape[1] >= 6 and cloud.normals is not None:
            array[:, 3:6] = normals
        else:
            array = np.concatenate([array, normals.astype(array.dtype)], 1)
    with open(path, "wb") as f:
        np.save(f, array)


def _read_npz(path: Path) -> PointCloudFile:
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    key = next((k for k in _NPZ_KEYS if k in arrays), None)
    if key is None:
        raise CloudFileError(f"no points array in the archive: expected one of {', '.join(_NPZ_KEYS)}, found {', '.join(arrays) or 'none'}")
    points = arrays[key]
    if points.ndim != 2 or points.shape[1] < 3:
        raise CloudFileError(f"'{key}' must be (N, >=3), got shape {points.shape}")
    normals = arrays.get("normals")
    normals = normals.astype(np.float64) if normals is not None and normals.shape == (len(points), 3) else None
    return PointCloudFile(points[:, :3].astype(np.float64), normals, "npz", (key, arrays))


def _write_npz(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: Optional[np.ndarray]) -> None:
    key, arrays = cloud.source if cloud.source is not None else ("points", {"points": points})
    arrays = dict(arrays)
    original = arrays[key]
    updated = original.copy()
    updated[:, :3] = points
    arrays[key] = updated
    if normals is not None:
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
    points = np.stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64), np.asarray(las.z, dtype=np.float64)], 1)
    names = set(las.point_format.dimension_names)
    normals = np.stack([np.asarray(las[c], dtype=np.float64) for c in ("nx", "ny", "nz")], 1) if {"nx", "ny", "nz"} <= names else None
    return PointCloudFile(points, normals, "las", las)


def _write_las(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: Optional[np.ndarray]) -> None:
    import laspy

    las = cloud.source
    if las is None:
        header = laspy.LasHeader(point_format=3, version="1.2")
        header.offsets = points.min(0)
        header.scales = np.full(3, 1e-4)  # 0.1 mm in the file's units
        las = laspy.LasData(header)
        las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    else:
        las = laspy.LasData(las.header.copy(), points=las.points.copy())
        las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]  # quantised to the header's scale and offset
    if normals is not None:
        if not {"nx", "ny", "nz"} <= set(las.point_format.dimension_names):
            las.add_extra_dims([laspy.ExtraBytesParams(name=c, type=np.float32) for c in ("nx", "ny", "nz")])
        for i, c in enumerate(("nx", "ny", "nz")):
            las[c] = normals[:, i].astype(np.float32)
    las.write(str(path))


_READERS = {"ply": _read_ply, "text": _read_text, "npy": _read_npy, "npz": _read_npz, "las": _read_las}
_WRITERS = {"ply": _write_ply, "text": _write_text, "npy": _write_npy, "npz": _write_npz, "las": _write_las}


# Small helpers kept for the demo and the tests ---------------------------------------------------

def save_ply(path: PathLike, points: torch.Tensor, normals: Optional[torch.Tensor] = None, binary: bool = True) -> None:
    """Write points (N, 3) and optional normals (N, 3) as a new PLY file (binary unless ``binary=False``)."""
    cloud = PointCloudFile(points.detach().cpu().double().numpy(), None, "ply")
    if not binary:
        vertex = np.empty(len(cloud.points), dtype=[(c, "<f8") for c in "xyz"])
        cloud = replace(cloud, source=PlyData([PlyElement.describe(vertex, "vertex")], text=True))
    write_cloud(path, cloud, cloud.points, None if normals is None else normals.detach().cpu().double().numpy())


def load_points(path: PathLike) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Points (N, 3) float64 and normals (N, 3) or None from any supported file."""
    cloud = read_cloud(path)
    normals = None if cloud.normals is None else torch.as_tensor(cloud.normals)
    return torch.as_tensor(cloud.points), normals
