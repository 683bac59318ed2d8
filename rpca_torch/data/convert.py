"""Writing a cloud in another format than its own, with its per-point attributes.

A cloud's attributes are its per-point values besides x y z, each an (N,) array with a name:
PLY vertex properties, LAS dimensions, the named (or ``column4``, ``column5``... unnamed)
columns of a text table or an NPY array, the extra columns and per-point arrays of an NPZ
archive. Each target format holds them as its own kind of field: PLY vertex properties, NPZ
arrays, text columns named in a header, LAS standard dimensions or extra bytes, NPY columns
(numbers only; an NPY names no columns). What a target cannot hold (text in a binary format,
a PLY face element, a per-archive NPZ array) is refused with a :class:`CloudFileError`, never
dropped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import FORMATS, NORMAL_NAMES, CloudFileError, PointCloudFile, add_las_normals
from .text import table_attributes, write_new_table


def needs_conversion(cloud: PointCloudFile, path: Path) -> bool:
    """Whether writing ``cloud`` to ``path`` changes its format (CSV and white-space tables differ)."""
    kind = FORMATS[path.suffix.lower()]
    if kind != cloud.kind:
        return True
    return kind == "text" and (cloud.source.delimiter == ",") != (path.suffix.lower() == ".csv")


def write_converted(path: Path, cloud: PointCloudFile, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write a cloud in another format than it was read in, with its attributes.

    Write points (N, 3), the cloud's attributes and, if given, normals (N, 3) (replacing any
    attributes nx ny nz) in the format of ``path``'s extension.
    """
    attributes = attributes_of(cloud)
    if normals is not None:
        for i, name in enumerate(NORMAL_NAMES):
            attributes[name] = normals[:, i].astype(np.float32)
    kind = FORMATS[path.suffix.lower()]
    if kind != "text":
        text = [name for name, values in attributes.items() if values.dtype.kind not in "biuf"]
        if text:
            raise CloudFileError(
                f"the attribute(s) {', '.join(text)} hold text, which {path.suffix} cannot store; write .csv, .xyz or "
                ".txt"
            )
    _NEW_WRITERS[kind](path, points, attributes)


def attributes_of(cloud: PointCloudFile) -> dict[str, np.ndarray]:
    """The per-point attributes (N,) of ``cloud`` by name, in the file's order."""
    return _ATTRIBUTES[cloud.kind](cloud)


def _ply_attributes(cloud: PointCloudFile) -> dict[str, np.ndarray]:
    ply = cloud.source.data
    others = [e.name for e in ply.elements if e.name != "vertex"]
    if others:
        raise CloudFileError(f"the PLY element(s) {', '.join(others)} can only be stored in a PLY file")
    vertex = ply["vertex"].data
    lists = [n for n in vertex.dtype.names if vertex.dtype[n].kind == "O"]
    if lists:
        raise CloudFileError(f"the PLY list property(ies) {', '.join(lists)} can only be stored in a PLY file")
    return {n: np.asarray(vertex[n]) for n in vertex.dtype.names if n not in "xyz"}


def _text_attributes(cloud: PointCloudFile) -> dict[str, np.ndarray]:
    return table_attributes(cloud.source)


def _npy_attributes(cloud: PointCloudFile) -> dict[str, np.ndarray]:
    return _columns(cloud.source)


def _columns(array: np.ndarray) -> dict[str, np.ndarray]:
    return {f"column{j + 1}": array[:, j] for j in range(3, array.shape[1])}


def _npz_attributes(cloud: PointCloudFile) -> dict[str, np.ndarray]:
    key, arrays = cloud.source
    count = len(cloud.points)
    attributes = _columns(arrays[key])
    for name, array in arrays.items():
        if name == key:
            continue
        if array.ndim == 0 or array.shape[0] != count or array.ndim > 2:
            raise CloudFileError(
                f"the archive's array {name!r} of shape {array.shape} is not one value per point; only .npz can store "
                "it"
            )
        if name == "normals" and array.shape == (count, 3):
            attributes.update(zip(NORMAL_NAMES, array.T, strict=True))
        elif array.ndim == 1:
            attributes[name] = array
        else:
            attributes.update((f"{name}{j + 1}", array[:, j]) for j in range(array.shape[1]))
    return attributes


def _las_attributes(cloud: PointCloudFile) -> dict[str, np.ndarray]:
    las = cloud.source
    return {n: np.asarray(las[n]) for n in las.point_format.dimension_names if n not in ("X", "Y", "Z")}


def _new_ply(path: Path, points: np.ndarray, attributes: dict[str, np.ndarray]) -> None:
    from plyfile import PlyData, PlyElement

    fields = [(c, "<f8") for c in "xyz"] + [(n, _ply_type(v)) for n, v in attributes.items()]
    vertex = np.empty(len(points), dtype=fields)
    for i, c in enumerate("xyz"):
        vertex[c] = points[:, i]
    for name, values in attributes.items():
        vertex[name] = values
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))


def _ply_type(values: np.ndarray) -> str:
    """The PLY property type for values (PLY has no 64-bit integers: int32 where they fit, else double)."""
    if values.dtype.kind == "b":
        return "u1"
    if values.dtype.itemsize <= 4 or values.dtype.kind == "f":
        return values.dtype.str
    info = np.iinfo(np.int32 if values.dtype.kind == "i" else np.uint32)
    fits = values.size == 0 or (values.min() >= info.min and values.max() <= info.max)
    return ("<i4" if values.dtype.kind == "i" else "<u4") if fits else "<f8"


def _new_text(path: Path, points: np.ndarray, attributes: dict[str, np.ndarray]) -> None:
    write_new_table(path, points, attributes)


def _new_npy(path: Path, points: np.ndarray, attributes: dict[str, np.ndarray]) -> None:
    table = np.column_stack([points, *(v.astype(np.float64) for v in attributes.values())])
    with open(path, "wb") as f:
        np.save(f, table)


def _new_npz(path: Path, points: np.ndarray, attributes: dict[str, np.ndarray]) -> None:
    if "points" in attributes:
        raise CloudFileError("an attribute is named 'points', the name of the coordinates in the archive")
    with open(path, "wb") as f:
        np.savez(f, points=points, **attributes)


def _new_las(path: Path, points: np.ndarray, attributes: dict[str, np.ndarray]) -> None:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = points.min(0)
    header.scales = np.full(3, 1e-4)  # 0.1 mm in the file's units
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    standard = set(las.point_format.dimension_names)
    normals = [attributes.pop(n) for n in NORMAL_NAMES] if set(NORMAL_NAMES) <= set(attributes) else None
    extra = [n for n in attributes if n not in standard]
    las.add_extra_dims([laspy.ExtraBytesParams(name=n, type=_las_type(attributes[n])) for n in extra])
    for name, values in attributes.items():
        las[name] = values
    if normals is not None:
        add_las_normals(las, np.stack(normals, 1))
    las.write(str(path))


def _las_type(values: np.ndarray) -> np.dtype:
    return np.dtype(np.uint8) if values.dtype.kind == "b" else values.dtype.newbyteorder("=")


_ATTRIBUTES = {
    "ply": _ply_attributes,
    "text": _text_attributes,
    "npy": _npy_attributes,
    "npz": _npz_attributes,
    "las": _las_attributes,
}
_NEW_WRITERS = {"ply": _new_ply, "text": _new_text, "npy": _new_npy, "npz": _new_npz, "las": _new_las}
