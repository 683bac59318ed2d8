"""Text point tables (XYZ, TXT, PTS, CSV): read, and write back changing only the coordinates.

Every line is kept as read, line ending included (CRLF, blank lines, comments anywhere, a UTF-8
byte-order mark, the point-count line of a PTS file, quoted CSV fields, column alignment). A data
line is one whose first three fields are numbers; writing replaces the text from the first
coordinate to the end of the third and nothing else. New normals replace the columns a header
names ``nx ny nz``, else they are appended as three columns (and to a header row of names).
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

COMMENT_PREFIXES = ("#", "//")
BOM = "\ufeff"
_NORMAL_NAMES = ["nx", "ny", "nz"]
# The first three fields of a line and what follows them: white space, or commas (CSV).
_FIRST_THREE = {
    None: re.compile(r"\s*(\S+)(\s+)(\S+)\s+(\S+)"),
    ",": re.compile(r"\s*([^,]*?)\s*(,)\s*([^,]*?)\s*,\s*([^,\r\n]*?)\s*(?=,|$)"),
}


class TextTableError(ValueError):
    """A text table that cannot be read; the message says why."""


@dataclass
class TextTable:
    """A text point table as read.

    lines: every line with its line ending. data: (M,) index into lines of each point's line.
    spans: (M, 2) start and end, within its line, of the text of the three coordinates.
    delimiter: "," for CSV, None for white space. names: lower-case column names from a header
    row (x y z first), or []. name_line: the index of that header row, or None.
    columns: fields per data line.
    """

    lines: list[str]
    data: np.ndarray
    spans: np.ndarray
    delimiter: str | None
    names: list[str]
    name_line: int | None
    columns: int

    def fields(self, row: int) -> list[str]:
        """All fields of data line ``row`` (CSV quoting understood)."""
        return _split(_content(self.lines[self.data[row]]), self.delimiter)


def read_table(path: Path) -> tuple:
    """(points (M, 3) float64, normals (M, 3) or None, TextTable) of a text point file."""
    delimiter = "," if path.suffix.lower() == ".csv" else None
    with open(path, encoding="utf-8", newline="") as f:
        lines = f.read().splitlines(keepends=True)
    pattern = _FIRST_THREE[delimiter]
    data, spans, coords = [], [], []
    names, name_line, columns = [], None, None
    for number, line in enumerate(lines):
        content = _content(line)
        offset = 1 if number == 0 and content.startswith(BOM) else 0
        stripped = content[offset:].strip()
        comment = not stripped or stripped.startswith(COMMENT_PREFIXES)
        fields = [] if comment else _split(stripped, delimiter)
        if comment or (not data and (not _is_number(fields[0]) or (len(fields) == 1 and stripped.isdigit()))):
            # a blank line, a comment, a title, a header row such as x,y,z,intensity, a PTS count
            header = _header_names(stripped, delimiter) if not data else []
            if header:
                names, name_line = header, number
            continue
        match = pattern.match(content, offset)
        if len(fields) < 3 or match is None:
            raise TextTableError(f"line {number + 1} has {len(fields)} column(s), at least 3 (x y z) are needed")
        if columns is None:
            columns = len(fields)
        elif len(fields) != columns:
            raise TextTableError(f"line {number + 1} has {len(fields)} columns, the first data line {columns}")
        try:
            coords.append([float(match.group(i)) for i in (1, 3, 4)])
        except ValueError as error:
            raise TextTableError(f"non-numeric coordinate: {error}") from None
        data.append(number)
        spans.append((match.start(1), match.end(4)))
    if not data:
        raise TextTableError("the file holds no points" + _why_no_points(lines, delimiter))
    table = TextTable(lines, np.array(data), np.array(spans), delimiter, names, name_line, columns)
    return np.array(coords), _normals(table), table


def write_table(path: Path, table: TextTable, points: np.ndarray, normals: np.ndarray | None) -> None:
    """Write ``table`` to ``path`` with new points (M, 3) and, if given, normals (M, 3)."""
    lines = list(table.lines)
    named = _normal_columns(table)
    for row, (number, (start, end)) in enumerate(zip(table.data, table.spans, strict=True)):
        line = lines[number]
        separator = "," if table.delimiter else _FIRST_THREE[None].match(line, int(line.startswith(BOM))).group(2)
        line = line[:start] + separator.join(repr(float(v)) for v in points[row]) + line[end:]
        if normals is not None:
            line = _with_normals(line, table.delimiter, separator, named, [repr(float(v)) for v in normals[row]])
        lines[number] = line
    if normals is not None and named is None and table.name_line is not None:
        header = lines[table.name_line]
        joiner = "," if table.delimiter else " "
        lines[table.name_line] = _content(header) + joiner + joiner.join(_NORMAL_NAMES) + _ending(header)
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.writelines(lines)


def write_new_table(path: Path, points: np.ndarray, attributes: dict) -> None:
    """A new text table of points and their attributes.

    A new text table: x y z and the (M,) ``attributes`` as columns, named in a header row
    (CSV), a ``# x y z ...`` comment (XYZ, TXT) or after the point count (PTS).
    """
    csv_file = path.suffix.lower() == ".csv"
    names = ["x", "y", "z", *attributes]
    columns = [points[:, 0], points[:, 1], points[:, 2], *attributes.values()]
    buffer = io.StringIO()
    if csv_file:
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(names)
        for row in zip(*columns, strict=True):
            writer.writerow([_text(v) for v in row])
    else:
        if path.suffix.lower() == ".pts":
            buffer.write(f"{len(points)}\n")
        if attributes:
            buffer.write("# " + " ".join(names) + "\n")
        for row in zip(*columns, strict=True):
            buffer.write(" ".join(_text(v) for v in row) + "\n")
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(buffer.getvalue())


def table_attributes(table: TextTable) -> dict:
    """Columns 4 on, by header name (``column4`` and on where unnamed).

    Numbers as int64 or float64 arrays where every value parses, else the text.
    """
    extra = [table.fields(row)[3:] for row in range(len(table.data))]
    names = (
        table.names
        if len(table.names) == table.columns
        else ["x", "y", "z"] + [f"column{i + 1}" for i in range(3, table.columns)]
    )
    attributes = {}
    for j, name in enumerate(names[3:]):
        values = [r[j] for r in extra]
        attributes[name] = _parsed(values)
    return attributes


def _parsed(values: list[str]) -> np.ndarray:
    for kind in (int, float):
        try:
            return np.array([kind(v) for v in values])
        except ValueError:
            continue
    return np.array(values, dtype=object)


def _text(value) -> str:
    return repr(float(value)) if isinstance(value, (float, np.floating)) else str(value)


def _normals(table: TextTable) -> np.ndarray | None:
    """The normals a text table holds, if any.

    Normals as read: the columns a header names nx ny nz or, without names, columns 4-6 when
    they are unit vectors (x y z nx ny nz files). Only the named ones are replaced on writing.
    """
    named = _normal_columns(table)
    if named is None and (table.names or table.columns < 6):
        return None
    where = named or [3, 4, 5]
    try:
        normals = np.array([[float(table.fields(row)[c]) for c in where] for row in range(len(table.data))])
    except ValueError:
        return None
    if named is None and not np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3):
        return None
    return normals


def _normal_columns(table: TextTable) -> list[int] | None:
    if len(table.names) == table.columns and all(n in table.names for n in _NORMAL_NAMES):
        return [table.names.index(n) for n in _NORMAL_NAMES]
    return None


def _with_normals(line: str, delimiter: str | None, separator: str, named: list[int] | None, normals: list[str]) -> str:
    content, ending = _content(line), _ending(line)
    if named is None:
        return content.rstrip() + separator + separator.join(normals) + ending
    fields = _split(content.strip(), delimiter)
    for column, value in zip(named, normals, strict=True):
        fields[column] = value
    if delimiter:
        buffer = io.StringIO()
        csv.writer(buffer, lineterminator="").writerow(fields)
        return buffer.getvalue() + ending
    return separator.join(fields) + ending


def _header_names(text: str, delimiter: str | None) -> list[str]:
    """Column names of a header row ('x,y,z,intensity', '# x y z nx ny nz'), or []."""
    for prefix in COMMENT_PREFIXES:
        if text.startswith(prefix):
            text = text[len(prefix) :]
    names = [n.strip().lower() for n in _split(text.strip(), delimiter)]
    return names if names[:3] == ["x", "y", "z"] else []


def _split(text: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return text.split()
    if '"' in text:
        return next(csv.reader([text]))
    return [v.strip() for v in text.split(delimiter)]


def _content(line: str) -> str:
    return line.rstrip("\r\n")


def _ending(line: str) -> str:
    return line[len(_content(line)) :]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _why_no_points(lines: list[str], delimiter: str | None) -> str:
    sample = next((_content(line).lstrip(BOM).strip() for line in lines if _content(line).strip()), "")
    if ";" in sample:
        return "; its columns are separated by ';': only ',' (CSV) and white space (XYZ, TXT, PTS) are read"
    if delimiter is None and re.search(r"\d,\d", sample):
        return "; numbers must use '.' as the decimal mark"
    what = "commas" if delimiter else "white space"
    return f": no line starts with three numbers separated by {what}"
