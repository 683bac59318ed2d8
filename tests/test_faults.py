"""The command line under hostile input and faults: the C cases of ../shared/cases/reliability.md.

Nothing lost (no input or output replaced, no attribute dropped, no partial file left), nothing
silently wrong (no wrapped integers, no non-finite output called done), and a clear message with
the right exit status instead of a traceback or a hang.
"""

import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import noisy_sphere_array
from plyfile import PlyData, PlyElement

import rpca_torch.cli as cli
import rpca_torch.data.io as io
from rpca_torch.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, main
from rpca_torch.data.io import read_cloud


def ply(path, columns, text=False, **kwargs):
    vertex = np.empty(len(next(iter(columns.values()))), dtype=[(k, np.asarray(c).dtype) for k, c in columns.items()])
    for k, c in columns.items():
        vertex[k] = c
    PlyData([PlyElement.describe(vertex, "vertex")], text=text, **kwargs).write(str(path))


def xyz_columns(p, dtype="f4"):
    return {c: p[:, i].astype(dtype) for i, c in enumerate("xyz")}


def report_lines(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


def run(*args):
    return main([str(a) for a in args] + ["-q"])


@pytest.fixture
def cloud_ply(tmp_path):
    path = tmp_path / "a.ply"
    ply(
        path,
        {**xyz_columns(noisy_sphere_array(300)), "red": np.full(300, 7, "u1")},
        obj_info=["scanner XYZ-1"],
        comments=["c1"],
    )
    return path


# Data loss --------------------------------------------------------------------------------------


def test_outputs_follow_the_umask(cloud_ply, tmp_path):
    """C1: not mkstemp's 0600."""
    old = os.umask(0o022)
    try:
        assert run(cloud_ply, "-o", tmp_path / "out") == EXIT_OK
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "out" / "a.ply").stat().st_mode) == 0o644


def test_outputs_with_one_name_are_refused_before_running(tmp_path, capsys):
    """C2: two folders' scan.ply, or scan.ply and scan.xyz under --format npy, would write one file."""
    for folder in ("d1", "d2"):
        (tmp_path / folder).mkdir()
        np.savetxt(tmp_path / folder / "scan.xyz", noisy_sphere_array(100))
    assert run(tmp_path / "d1" / "scan.xyz", tmp_path / "d2" / "scan.xyz", "-o", tmp_path / "out") == EXIT_USAGE
    message = capsys.readouterr().err
    assert "d1/scan.xyz" in message and "d2/scan.xyz" in message and not (tmp_path / "out").exists()
    np.save(tmp_path / "d1" / "scan.npy", noisy_sphere_array(100))
    assert run(tmp_path / "d1", "-o", tmp_path / "out", "--format", "npz") == EXIT_USAGE
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("role", ["input", "output"])
def test_report_on_an_input_or_output_is_refused(tmp_path, role):
    """C3."""
    source = tmp_path / "keep.xyz"
    np.savetxt(source, noisy_sphere_array(100))
    before = source.read_bytes()
    report = source if role == "input" else tmp_path / "out" / "keep.xyz"
    assert run(source, "-o", tmp_path / "out", "--report", report) == EXIT_USAGE
    assert source.read_bytes() == before and not (tmp_path / "out").exists()


def test_normals_never_overwrite_attribute_columns(tmp_path):
    """C4: appended to unnamed columns (colours, one-hot vectors), into named nx ny nz, header extended."""
    p = noisy_sphere_array(200)
    rgb = np.random.default_rng(1).integers(0, 255, (200, 3))
    np.save(tmp_path / "rgb.npy", np.c_[p, rgb])
    np.save(tmp_path / "mm.npy", np.round(p * 1000).astype(np.int32))
    with open(tmp_path / "onehot.xyz", "w") as f:
        f.writelines(
            f"{r[0]:.5f} {r[1]:.5f} {r[2]:.5f} {int(i % 3 == 0)} {int(i % 3 == 1)} {int(i % 3 == 2)}\n"
            for i, r in enumerate(p)
        )
    with open(tmp_path / "named.xyz", "w") as f:
        f.write("# x y z r g b nx ny nz\n")
        f.writelines(f"{r[0]:.5f} {r[1]:.5f} {r[2]:.5f} 10 20 30 1 0 0\n" for r in p)
    with open(tmp_path / "h.csv", "w") as f:
        f.write("x,y,z,intensity\n")
        f.writelines(f"{r[0]:.5f},{r[1]:.5f},{r[2]:.5f},7\n" for r in p)
    np.savez(tmp_path / "n.npz", points=p, normals=np.ones((10, 3)))
    out = tmp_path / "out"
    assert run(tmp_path, "-o", out, "--normals", "--report", tmp_path / "r.json") == EXIT_FAILED
    table = np.load(out / "rgb.npy")
    assert table.shape == (200, 9) and np.array_equal(table[:, 3:6], rgb)
    np.testing.assert_allclose(np.linalg.norm(table[:, 6:], axis=1), 1, atol=1e-5)
    ints = np.load(out / "mm.npy")  # an integer array cannot hold normals: float64, values kept
    assert ints.dtype == np.float64 and ints.shape == (200, 6)
    np.testing.assert_allclose(np.linalg.norm(ints[:, 3:], axis=1), 1, atol=1e-5)
    onehot = np.loadtxt(out / "onehot.xyz")
    assert onehot.shape == (200, 9) and np.array_equal(onehot[:, 3:6], np.loadtxt(tmp_path / "onehot.xyz")[:, 3:])
    named = np.loadtxt(out / "named.xyz")
    assert named.shape == (200, 9) and np.array_equal(named[:, 3:6], np.tile([10, 20, 30], (200, 1)))
    np.testing.assert_allclose(np.linalg.norm(named[:, 6:], axis=1), 1, atol=1e-5)
    assert (out / "h.csv").read_text().splitlines()[0] == "x,y,z,intensity,nx,ny,nz"
    failed = {Path(r["path"]).name: r["error"] for r in report_lines(tmp_path / "r.json") if r["status"] == "failed"}
    assert list(failed) == ["n.npz"] and "not one normal per point" in failed["n.npz"]


def test_format_conversion_carries_attributes(cloud_ply, tmp_path):
    """C23: into NPZ arrays, PLY properties and CSV columns; refused where the target cannot hold one."""
    with open(tmp_path / "pts.xyz", "w") as f:
        f.writelines(f"{r[0]:.5f} {r[1]:.5f} {r[2]:.5f} {i} label{i}\n" for i, r in enumerate(noisy_sphere_array(100)))
    assert run(cloud_ply, "-o", tmp_path / "npz", "--format", "npz") == EXIT_OK
    with np.load(tmp_path / "npz" / "a.npz") as archive:
        assert sorted(archive.files) == ["points", "red"] and (archive["red"] == 7).all()
    assert run(cloud_ply, "-o", tmp_path / "csv", "--format", "csv") == EXIT_OK
    assert (tmp_path / "csv" / "a.csv").read_text().splitlines()[0] == "x,y,z,red"
    assert read_cloud(tmp_path / "csv" / "a.csv").points.shape == (300, 3)
    assert run(tmp_path / "pts.xyz", "-o", tmp_path / "csv", "--format", "csv") == EXIT_OK
    assert (tmp_path / "csv" / "pts.csv").read_text().splitlines()[1].endswith(",0,label0")
    report = tmp_path / "r.json"
    assert run(tmp_path / "pts.xyz", "-o", tmp_path / "ply", "--format", "ply", "--report", report) == EXIT_FAILED
    assert "column5" in report_lines(report)[0]["error"] and "text" in report_lines(report)[0]["error"]
    assert not (tmp_path / "ply").exists() or not list((tmp_path / "ply").iterdir())


def test_integer_coordinates_are_rounded_never_wrapped(tmp_path):
    """C5: int32 rounded; uint8 values that fall outside [0, 255] are refused with the reason."""
    p = noisy_sphere_array(200)
    np.save(tmp_path / "mm.npy", np.round(p * 1000).astype(np.int32))
    np.save(tmp_path / "mmf.npy", np.round(p * 1000))
    u = np.random.default_rng(0).integers(0, 255, (100, 3)).astype("u1")
    ply(tmp_path / "u8.ply", xyz_columns(u, "u1"))
    report = tmp_path / "r.json"
    assert run(tmp_path, "-o", tmp_path / "out", "--report", report) == EXIT_FAILED
    assert np.array_equal(np.load(tmp_path / "out" / "mm.npy"), np.round(np.load(tmp_path / "out" / "mmf.npy")))
    record = next(r for r in report_lines(report) if r["path"].endswith("u8.ply"))
    assert record["status"] == "failed" and "outside the range [0, 255]" in record["error"]
    assert not (tmp_path / "out" / "u8.ply").exists()


def test_killed_writes_leave_nothing_behind_after_the_next_run(tmp_path):
    """C11: a SIGKILLed write's temporary is removed by the next run, even one that skips the file."""
    np.save(tmp_path / "a.npy", noisy_sphere_array(100))
    out = tmp_path / "out"
    assert run(tmp_path / "a.npy", "-o", out) == EXIT_OK
    stale = out / ".a.npy.k1ll3d0x.tmp.npy"
    stale.write_bytes(b"half a file")
    assert run(tmp_path / "a.npy", "-o", out, "--skip-existing") == EXIT_OK
    assert sorted(p.name for p in out.iterdir()) == ["a.npy"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_cleanly_with_the_report_of_what_was_done(tmp_path, monkeypatch, capsys, signum):
    """C11, C12: SIGTERM and Ctrl-C mid-write: no temporary left, the finished files reported, 128 + N."""
    for i in range(3):
        np.save(tmp_path / f"s{i}.npy", noisy_sphere_array(100, i))
    write = io._WRITERS["npy"]

    def interrupted(path, cloud, points, normals):
        if "s1" in path.name:
            path.write_bytes(b"half")
            os.kill(os.getpid(), signum)  # SIGTERM: our handler; SIGINT: Python's KeyboardInterrupt
        write(path, cloud, points, normals)

    monkeypatch.setitem(io._WRITERS, "npy", interrupted)
    # Ctrl-C as an interactive shell delivers it: Python's own handler, whatever this process inherited
    # (a shell starts background jobs with SIGINT ignored) or an earlier test left.
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    out, report = tmp_path / "out", tmp_path / "r.json"
    try:
        assert run(tmp_path, "-o", out, "--report", report) == 128 + signum
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert sorted(p.name for p in out.iterdir()) == ["s0.npy"]
    assert [(Path(r["path"]).name, r["status"]) for r in report_lines(report)] == [("s0.npy", "done")]
    assert f"stopped by {signal.Signals(signum).name} after 1 of 3 files" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_a_dead_reader_fails_only_its_file(tmp_path, monkeypatch):
    """C28: a reading process killed (as by the OOM killer) fails that file; the run goes on."""
    for i in range(5):
        np.save(tmp_path / f"s{i}.npy", noisy_sphere_array(100, i))
    monkeypatch.setattr(cli, "read_job", fatal_reader)
    report = tmp_path / "r.json"
    assert run(tmp_path, "-o", tmp_path / "out", "--workers", "2", "--report", report) == EXIT_FAILED
    status = {Path(r["path"]).name: (r["status"], r["error"]) for r in report_lines(report)}
    assert status["s2.npy"][0] == "failed" and "died" in status["s2.npy"][1]
    assert all(status[f"s{i}.npy"] == ("done", None) for i in (0, 1, 3, 4))


def fatal_reader(job, read=cli.read_job):
    """Reads as the CLI does, except that reading s2.npy kills the reading process."""
    if job.source.name == "s2.npy":
        os.kill(os.getpid(), signal.SIGKILL)
    return read(job)


def test_report_problems_are_found_before_the_run(cloud_ply, tmp_path):
    """C10: a folder, or a path under a file: exit 2, nothing processed."""
    (tmp_path / "rdir").mkdir()
    (tmp_path / "afile").write_text("x")
    for report in (tmp_path / "rdir", tmp_path / "afile" / "r.json"):
        assert run(cloud_ply, "-o", tmp_path / "out", "--report", report) == EXIT_USAGE
        assert not (tmp_path / "out").exists()


def test_a_report_that_cannot_be_written_leaves_no_empty_file(cloud_ply, tmp_path, monkeypatch, capsys):
    """C10: a full disk while writing the report: a message, exit 1, no 0-byte report."""

    def full(file, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli, "_write_all", full)
    report = tmp_path / "r.json"
    assert run(cloud_ply, "-o", tmp_path / "out", "--report", report) == EXIT_FAILED
    assert "cannot write the report" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply", "out"]


# Silently wrong geometry --------------------------------------------------------------------------


def test_coordinates_near_the_float_limits_are_denoised_or_refused(tmp_path):
    """C6: float32 1e37 and float64 1e300 files give finite outputs (float32 computing included)."""
    h = np.random.default_rng(0).random((100, 3)) * 1e37
    h[0] = -3e37
    ply(tmp_path / "huge32.ply", xyz_columns(h))
    ply(tmp_path / "huge64.ply", xyz_columns(np.random.default_rng(1).normal(size=(100, 3)) * 1e300, "f8"))
    assert run(tmp_path, "-o", tmp_path / "out") == EXIT_OK
    for name, scale in (("huge32.ply", 3e37), ("huge64.ply", 3e300)):
        before, after = read_cloud(tmp_path / name).points, read_cloud(tmp_path / "out" / name).points
        assert np.isfinite(after).all() and np.abs(after - before).max() < scale


def test_never_writes_non_finite_coordinates(cloud_ply, tmp_path):
    with pytest.raises(io.CloudFileError, match="non-finite"):
        io.write_cloud(tmp_path / "b.ply", read_cloud(cloud_ply), np.full((300, 3), np.nan))
    assert not list(tmp_path.glob("*b.ply*"))


def test_two_points_pass_through_bit_for_bit(tmp_path):
    """C24."""
    ply(tmp_path / "two.ply", xyz_columns(noisy_sphere_array(2)))
    assert run(tmp_path / "two.ply", "-o", tmp_path / "out") == EXIT_OK
    a, b = (PlyData.read(str(p))["vertex"].data.tobytes() for p in (tmp_path / "two.ply", tmp_path / "out" / "two.ply"))
    assert a == b


def test_complex_coordinates_are_refused(tmp_path):
    """C27."""
    np.save(tmp_path / "c.npy", noisy_sphere_array(50).astype(np.complex128) + 1j)
    report = tmp_path / "r.json"
    assert run(tmp_path / "c.npy", "-o", tmp_path / "out", "--report", report) == EXIT_FAILED
    assert "real numbers" in report_lines(report)[0]["error"]


# Crashes and hangs instead of clear errors --------------------------------------------------------


def test_a_link_to_a_file_outside_its_folder(cloud_ply, tmp_path):
    """C8: processed, named after the link."""
    (tmp_path / "l" / "sub").mkdir(parents=True)
    (tmp_path / "l" / "sub" / "link.ply").symlink_to(cloud_ply)
    assert run(tmp_path / "l" / "sub", "-o", tmp_path / "out") == EXIT_OK
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["link.ply"]


@pytest.mark.parametrize("device", ["gpu", "", "cuda:x"])
def test_a_malformed_device_is_a_usage_error(cloud_ply, tmp_path, device, capsys):
    """C9."""
    with pytest.raises(SystemExit) as exit_:
        main([str(cloud_ply), "-o", str(tmp_path / "out"), "--device", device])
    assert exit_.value.code == EXIT_USAGE and "cpu, cuda, cuda:N or mps" in capsys.readouterr().err


def test_long_valid_names(cloud_ply, tmp_path):
    """C13: a 250-byte name (ext4 allows 255) still gets a temporary name that fits."""
    (tmp_path / "n").mkdir()
    long_name = "a" * 246 + ".ply"
    (tmp_path / "n" / long_name).write_bytes(cloud_ply.read_bytes())
    assert run(tmp_path / "n", "-o", tmp_path / "out") == EXIT_OK
    assert [p.name for p in (tmp_path / "out").iterdir()] == [long_name]


def test_missing_or_unsupported_explicit_inputs_are_failures(cloud_ply, tmp_path, capsys):
    """C14: reported, exit 1; --quiet still lists the failures."""
    (tmp_path / "scan.obj").write_text("v 1 2 3\n")
    report = tmp_path / "r.json"
    assert (
        run(cloud_ply, tmp_path / "typo.ply", tmp_path / "scan.obj", "-o", tmp_path / "out", "--report", report)
        == EXIT_FAILED
    )
    errors = {Path(r["path"]).name: r["error"] for r in report_lines(report) if r["status"] == "failed"}
    assert (
        errors == {"typo.ply": "no such file", "scan.obj": errors["scan.obj"]}
        and "unsupported extension" in errors["scan.obj"]
    )
    err = capsys.readouterr().err
    assert "typo.ply: no such file" in err and "scan.obj" in err


def test_one_bad_cloud_fails_only_itself_in_a_batch(tmp_path, monkeypatch):
    """C7: a batch that fails is retried cloud by cloud."""
    for i, n in enumerate((100, 101, 102)):
        np.save(tmp_path / f"{i}.npy", noisy_sphere_array(n, i))
    denoise = cli.rpca_denoise

    def fragile(x, k, lengths, **kwargs):
        if 101 in lengths.tolist():
            raise RuntimeError("this cloud breaks the filter")
        return denoise(x, k, lengths, **kwargs)

    monkeypatch.setattr(cli, "rpca_denoise", fragile)
    report = tmp_path / "r.json"
    assert run(tmp_path, "-o", tmp_path / "out", "--batch-size", "3", "--report", report) == EXIT_FAILED
    assert [r["status"] for r in report_lines(report)] == ["done", "failed", "done"]


@pytest.mark.parametrize(
    "env, message",
    [
        ({"RANK": "0", "WORLD_SIZE": "2"}, "MASTER_ADDR or MASTER_PORT is not set"),
        ({"WORLD_SIZE": "0"}, "do not describe a process"),
        (
            {"RANK": "3", "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29611"},
            "do not describe a process",
        ),
        ({"RANK": "abc", "WORLD_SIZE": "2"}, "must be integers"),
    ],
)
def test_stale_distributed_variables_are_refused(cloud_ply, tmp_path, monkeypatch, capsys, env, message):
    """C20."""
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert run(cloud_ply, "-o", tmp_path / "out") == EXIT_USAGE
    assert message in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_a_missing_peer_times_out_instead_of_hanging(cloud_ply, tmp_path):
    """C20: MASTER_ADDR set, the other rank never comes: a message after --rendezvous-timeout."""
    with socket.socket() as probe:  # a free port: nobody else answers there
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = dict(os.environ, RANK="0", WORLD_SIZE="2", MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "rpca_torch",
            str(cloud_ply),
            "-o",
            str(tmp_path / "out"),
            "-q",
            "--rendezvous-timeout",
            "2",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == EXIT_USAGE and "could not reach the other 1 process(es)" in done.stderr


def test_resume_into_an_output_folder_inside_a_recursive_input(cloud_ply, tmp_path):
    """C21: the output folder is not scanned as input, so --skip-existing resumes."""
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "a.ply").write_bytes(cloud_ply.read_bytes())
    assert run(tmp_path / "t", "-r", "-o", tmp_path / "t" / "clean") == EXIT_OK
    assert run(tmp_path / "t", "-r", "-o", tmp_path / "t" / "clean", "--skip-existing") == EXIT_OK
    assert sorted(str(p.relative_to(tmp_path / "t")) for p in (tmp_path / "t").rglob("*.ply")) == [
        "a.ply",
        "clean/a.ply",
    ]


# Formats ----------------------------------------------------------------------------------------


def test_text_layout_is_kept_byte_for_byte_except_coordinates(tmp_path):
    """C15, C17: CRLF, blank lines, aligned columns, quoted CSV fields, comments after the data, a BOM."""
    p = noisy_sphere_array(100)
    with open(tmp_path / "crlf.xyz", "w", newline="") as f:
        f.writelines(f"{r[0]:.5f} {r[1]:.5f} {r[2]:.5f}   {i:4d}\r\n" for i, r in enumerate(p))
        f.write("\r\n# end of scan\r\n")
    with open(tmp_path / "q.csv", "w") as f:
        f.write("x,y,z,name\n")
        f.writelines(f'{r[0]:.5f},{r[1]:.5f},{r[2]:.5f},"pt, {i}"\n' for i, r in enumerate(p))
    with open(tmp_path / "bom.xyz", "w", encoding="utf-8-sig") as f:
        f.writelines(f"{r[0]:.5f} {r[1]:.5f} {r[2]:.5f}\n" for r in p)
    assert run(tmp_path, "-o", tmp_path / "out") == EXIT_OK
    for name in ("crlf.xyz", "q.csv", "bom.xyz"):
        before = (tmp_path / name).read_bytes().split(b"\n")
        after = (tmp_path / "out" / name).read_bytes().split(b"\n")
        assert len(before) == len(after)
        for old, new in zip(before, after, strict=True):
            assert after_coordinates(old, name) == after_coordinates(new, name)
    assert (tmp_path / "out" / "bom.xyz").read_bytes().startswith(b"\xef\xbb\xbf")
    assert len(read_cloud(tmp_path / "out" / "bom.xyz").points) == 100


def after_coordinates(line: bytes, name: str) -> bytes:
    """A data line's bytes after its three coordinates (BOM included); other lines whole."""
    bom = b"\xef\xbb\xbf" if line.startswith(b"\xef\xbb\xbf") else b""
    body = line[len(bom) :]
    sep = rb"," if name.endswith(".csv") else rb"\s+"
    match = re.match(rb"\s*-?[\d.]+(?:e[-+]?\d+)?" + (sep + rb"-?[\d.]+(?:e[-+]?\d+)?") * 2, body)
    return bom + b"|" + body[match.end() :] if match else line


def test_standard_pts_layout(tmp_path):
    """C16: the first line is the point count."""
    with open(tmp_path / "scan.pts", "w") as f:
        f.write("100\n")
        f.writelines(f"{r[0]:.5f} {r[1]:.5f} {r[2]:.5f} {i} 10 20 30\n" for i, r in enumerate(noisy_sphere_array(100)))
    assert len(read_cloud(tmp_path / "scan.pts").points) == 100
    assert run(tmp_path / "scan.pts", "-o", tmp_path / "out") == EXIT_OK
    assert (tmp_path / "out" / "scan.pts").read_text().splitlines()[0] == "100"


def test_ply_obj_info_is_kept(cloud_ply, tmp_path):
    """C18."""
    assert run(cloud_ply, "-o", tmp_path / "out") == EXIT_OK
    out = PlyData.read(str(tmp_path / "out" / "a.ply"))
    assert out.obj_info == ["scanner XYZ-1"] and out.comments == ["c1"]


def test_ascii_ply_keeps_the_text_of_every_other_value(tmp_path):
    """C18: only the coordinates' text changes (each the shortest text of its float32 value)."""
    p = noisy_sphere_array(100)
    with open(tmp_path / "hand.ply", "w", newline="") as f:
        f.write(
            "ply\r\nformat ascii 1.0\r\ncomment hand-made\r\nelement vertex 100\r\nproperty float x\r\nproperty float "
            "y\r\n"
            "property float z\r\nproperty float intensity\r\nelement face 1\r\nproperty list uchar int "
            "vertex_indices\r\nend_header\r\n"
        )
        f.writelines(f"{r[0]:.5f}  {r[1]:.5f} {r[2]:.5f}   0.1\r\n" for r in p)
        f.write("3 0 1 2\r\n")
    assert run(tmp_path / "hand.ply", "-o", tmp_path / "out") == EXIT_OK
    before, after = ((d / "hand.ply").read_bytes().split(b"\r\n") for d in (tmp_path, tmp_path / "out"))
    assert before[:11] == after[:11] and before[111:] == after[111:]  # header, face, ending
    for old, new in zip(before[11:111], after[11:111], strict=True):
        assert old.split(b" ")[-3:] == new.split(b" ")[-3:]  # "   0.1": the value and its spacing
        assert np.allclose([float(v) for v in new.split()[:3]], [float(v) for v in old.split()[:3]], atol=0.2)
    out = read_cloud(tmp_path / "out" / "hand.ply").points
    assert all(str(np.float32(v)).encode() in after[11] for v in out[0])
