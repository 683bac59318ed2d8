"""Point-cloud files: every format round-trips, attributes carried through, coordinates exact."""

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from rpca_torch.data.io import CloudFileError, read_cloud, write_cloud


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def moved(points):
    return points + np.array([1e-3, -2e-3, 5e-4])


def ply_file(path, rng, text):
    n = 50
    vertex = np.empty(
        n,
        dtype=[
            ("x", "<f8"),
            ("y", "<f8"),
            ("z", "<f8"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("quality", "<f4"),
        ],
    )
    for c in "xyz":
        vertex[c] = rng.random(n) + 1e5  # far from the origin: float64 needed
    for c in ("red", "green", "blue"):
        vertex[c] = rng.integers(0, 255, n)
    vertex["quality"] = rng.random(n)
    face = np.array([([0, 1, 2],), ([2, 3, 4],)], dtype=[("vertex_indices", "i4", (3,))])
    PlyData(
        [PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")],
        text=text,
        comments=["made by a test"],
    ).write(str(path))
    return vertex


@pytest.mark.parametrize("text", [True, False], ids=["ascii", "binary"])
def test_ply_round_trip(tmp_path, rng, text):
    vertex = ply_file(tmp_path / "in.ply", rng, text)
    cloud = read_cloud(tmp_path / "in.ply")
    new = moved(cloud.points)
    write_cloud(tmp_path / "out.ply", cloud, new)
    out = PlyData.read(str(tmp_path / "out.ply"))
    assert out.text == text and out.comments == ["made by a test"]
    v = out["vertex"].data
    np.testing.assert_array_equal(np.stack([v[c] for c in "xyz"], 1), new)
    for c in ("red", "green", "blue", "quality"):
        np.testing.assert_array_equal(v[c], vertex[c])
    assert v.dtype == vertex.dtype
    np.testing.assert_array_equal(np.stack(out["face"].data["vertex_indices"]), [[0, 1, 2], [2, 3, 4]])


def test_ply_normals_added_then_replaced(tmp_path, rng):
    ply_file(tmp_path / "in.ply", rng, False)
    cloud = read_cloud(tmp_path / "in.ply")
    normals = np.tile([0.0, 0.0, 1.0], (50, 1))
    write_cloud(tmp_path / "a.ply", cloud, cloud.points, normals)
    again = read_cloud(tmp_path / "a.ply")
    np.testing.assert_array_equal(again.normals, normals)
    write_cloud(tmp_path / "b.ply", again, again.points, -normals)
    assert PlyData.read(str(tmp_path / "b.ply"))["vertex"].data.dtype.names.count("nx") == 1
    np.testing.assert_array_equal(read_cloud(tmp_path / "b.ply").normals, -normals)


@pytest.mark.parametrize("suffix, sep", [(".xyz", " "), (".txt", "\t"), (".csv", ",")])
def test_text_round_trip_keeps_other_columns_verbatim(tmp_path, rng, suffix, sep):
    points = rng.random((30, 3)) * 1000 + 4e5
    lines = [
        "# scanner export",
        sep.join(["x", "y", "z", "intensity", "label"]) if suffix == ".csv" else "# x y z intensity label",
    ]
    lines += [sep.join([repr(float(v)) for v in p] + [f"{i * 0.5:.1f}", f"0{i % 3}"]) for i, p in enumerate(points)]
    (tmp_path / f"in{suffix}").write_text("\n".join(lines) + "\n")
    cloud = read_cloud(tmp_path / f"in{suffix}")
    np.testing.assert_array_equal(cloud.points, points)
    new = moved(points)
    write_cloud(tmp_path / f"out{suffix}", cloud, new)
    out_lines = (tmp_path / f"out{suffix}").read_text().splitlines()
    assert out_lines[:2] == lines[:2]
    for i, line in enumerate(out_lines[2:]):
        fields = line.split(sep) if sep != " " else line.split()
        np.testing.assert_array_equal([float(v) for v in fields[:3]], new[i])  # exact: repr round-trips
        assert fields[3:] == [f"{i * 0.5:.1f}", f"0{i % 3}"]  # "01" stays "01"


def test_xyz_with_normals_reads_them_and_never_overwrites_unnamed_columns(tmp_path, rng):
    p = rng.random((20, 3))
    n = rng.standard_normal((20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.savetxt(tmp_path / "in.xyz", np.hstack([p, n]))
    cloud = read_cloud(tmp_path / "in.xyz")
    np.testing.assert_allclose(cloud.normals, n, atol=1e-15)
    write_cloud(tmp_path / "out.xyz", cloud, p, -n)
    out = np.loadtxt(tmp_path / "out.xyz")
    np.testing.assert_array_equal(out[:, 3:6], np.loadtxt(tmp_path / "in.xyz")[:, 3:])  # unnamed: kept
    np.testing.assert_allclose(out[:, 6:], -n, atol=1e-15)


def test_colour_columns_are_not_mistaken_for_normals(tmp_path, rng):
    table = np.hstack([rng.random((20, 3)), rng.integers(0, 255, (20, 3))])
    np.savetxt(tmp_path / "in.xyz", table, fmt="%.6f %.6f %.6f %d %d %d")
    cloud = read_cloud(tmp_path / "in.xyz")
    assert cloud.normals is None
    write_cloud(tmp_path / "out.xyz", cloud, cloud.points, np.ones((20, 3)) / 3**0.5)
    out = np.loadtxt(tmp_path / "out.xyz")
    np.testing.assert_array_equal(out[:, 3:6], table[:, 3:6])  # colours kept, normals appended
    assert out.shape[1] == 9


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_npy_round_trip(tmp_path, rng, dtype):
    array = rng.random((40, 5)).astype(dtype)
    np.save(tmp_path / "in.npy", array)
    cloud = read_cloud(tmp_path / "in.npy")
    new = moved(cloud.points)
    write_cloud(tmp_path / "out.npy", cloud, new)
    out = np.load(tmp_path / "out.npy")
    assert out.dtype == dtype and out.shape == (40, 5)
    np.testing.assert_array_equal(out[:, 3:], array[:, 3:])
    np.testing.assert_array_equal(out[:, :3], new.astype(dtype))


def test_npz_round_trip(tmp_path, rng):
    arrays = {"pos": rng.random((40, 3)), "label": rng.integers(0, 9, 40), "meta": np.array([1.0, 2.0])}
    np.savez(tmp_path / "in.npz", **arrays)
    cloud = read_cloud(tmp_path / "in.npz")
    new = moved(cloud.points)
    write_cloud(tmp_path / "out.npz", cloud, new, np.zeros((40, 3)))
    with np.load(tmp_path / "out.npz") as out:
        np.testing.assert_array_equal(out["pos"], new)
        np.testing.assert_array_equal(out["label"], arrays["label"])
        np.testing.assert_array_equal(out["meta"], arrays["meta"])
        assert out["normals"].shape == (40, 3)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_round_trip_keeps_fields_and_quantisation(tmp_path, rng, suffix):
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([500000.0, 4000000.0, 100.0])
    las = laspy.LasData(header)
    n = 100
    las.x = 500000 + rng.random(n) * 100
    las.y = 4000000 + rng.random(n) * 100
    las.z = 100 + rng.random(n) * 10
    las.intensity = rng.integers(0, 65535, n)
    las.classification = rng.integers(0, 10, n)
    las.red, las.green, las.blue = (rng.integers(0, 65535, n) for _ in range(3))
    las.write(str(tmp_path / f"in{suffix}"))
    cloud = read_cloud(tmp_path / f"in{suffix}")
    assert abs(cloud.points[:, 0].mean() - 500050) < 10
    new = cloud.points + np.array([0.01, -0.02, 0.005])
    write_cloud(tmp_path / f"out{suffix}", cloud, new, np.tile([0.0, 0.0, 1.0], (n, 1)))
    out = laspy.read(str(tmp_path / f"out{suffix}"))
    np.testing.assert_array_equal(out.header.scales, header.scales)
    np.testing.assert_array_equal(out.header.offsets, header.offsets)
    np.testing.assert_allclose(np.stack([out.x, out.y, out.z], 1), new, atol=0.0005 + 1e-9)  # half the 1 mm scale
    for field in ("intensity", "classification", "red", "green", "blue"):
        np.testing.assert_array_equal(np.asarray(out[field]), np.asarray(las[field]))
    np.testing.assert_array_equal(np.asarray(out["nz"]), np.ones(n, dtype=np.float32))


def test_conversion_between_formats_keeps_coordinates(tmp_path, rng):
    p = rng.random((25, 3))
    np.save(tmp_path / "in.npy", p)
    cloud = read_cloud(tmp_path / "in.npy")
    for suffix in (".ply", ".xyz", ".csv", ".npz", ".las"):
        write_cloud(tmp_path / f"out{suffix}", cloud, p)
        np.testing.assert_allclose(
            read_cloud(tmp_path / f"out{suffix}").points, p, atol=1e-4 if suffix == ".las" else 0
        )


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("empty.xyz", "", "no points"),
        ("short.xyz", "1 2\n3 4\n", "at least 3"),
        ("ragged.xyz", "1 2 3\n4 5 6 7\n", "columns"),
        ("nan.xyz", "1 2 3\nnan 1 2\n", "NaN"),
        ("words.xyz", "1 2 3\n4 five 6\n", "non-numeric"),
        ("bad.ply", "ply\nformat nonsense\n", "cannot read ply"),
        ("bad.npy", "not numpy", "not a NumPy .npy file"),
        ("bad.npz", "hello", "not a NumPy .npz archive"),
        ("semi.csv", "x;y;z\n1;2;3\n", "separated by ';'"),
        ("comma.xyz", "1,5 2,5 3,5\n", "decimal mark"),
        ("cloud.obj", "v 1 2 3", "unsupported extension"),
    ],
)
def test_unreadable_files_say_why(tmp_path, name, content, message):
    (tmp_path / name).write_text(content)
    with pytest.raises(CloudFileError, match=message):
        read_cloud(tmp_path / name)


def test_interrupted_write_leaves_no_file(tmp_path, rng, monkeypatch):
    import rpca_torch.data.io as io

    np.save(tmp_path / "in.npy", rng.random((10, 3)))
    cloud = read_cloud(tmp_path / "in.npy")

    def crash(path, *args):
        path.write_bytes(b"half a file")
        raise KeyboardInterrupt

    monkeypatch.setitem(io._WRITERS, "npy", crash)
    with pytest.raises(KeyboardInterrupt):
        write_cloud(tmp_path / "out.npy", cloud, cloud.points)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npy"]
