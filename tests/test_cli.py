"""End-to-end tests of the rpca-denoise command."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import noisy_sphere_array

from rpca_torch import RPCANet, rpca_denoise
from rpca_torch.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, PRESET_OPTIONS, main
from rpca_torch.data.io import read_cloud
from rpca_torch.module import PRESETS
from rpca_torch.net import NET_ITERATIONS
from rpca_torch.options import AUTO_K_CANDIDATES as PRESETS_AUTO_CANDIDATES
from rpca_torch.survey import unit_frame


def expected(points, **kwargs):
    """What the command computes: the cloud centred on its bounding-box centre, float32."""
    centre = (points.max(0) + points.min(0)) / 2
    out = rpca_denoise(torch.as_tensor(points - centre, dtype=torch.float32), 16, **kwargs).points
    return out.double().numpy() + centre


@pytest.fixture
def scans(tmp_path):
    """A folder of clouds in several formats, one in a subfolder."""
    root = tmp_path / "scans"
    (root / "sub").mkdir(parents=True)
    np.savetxt(root / "a.xyz", noisy_sphere_array(400, 0))
    np.save(root / "b.npy", np.hstack([noisy_sphere_array(300, 1), np.arange(300)[:, None]]))
    from plyfile import PlyData, PlyElement

    v = np.empty(350, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    p = noisy_sphere_array(350, 2)
    v["x"], v["y"], v["z"], v["red"] = p[:, 0], p[:, 1], p[:, 2], np.arange(350) % 256
    PlyData([PlyElement.describe(v, "vertex")]).write(str(root / "sub" / "c.ply"))
    return root


def digests(folder):
    return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()}


def read_report(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_folder_recursive_keeps_relative_paths_and_values(scans, tmp_path):
    out = tmp_path / "out"
    assert main([str(scans), "-r", "-o", str(out), "--quiet"]) == EXIT_OK
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == ["a.xyz", "b.npy", "sub/c.ply"]
    for name in ("a.xyz", "b.npy", "sub/c.ply"):
        np.testing.assert_allclose(read_cloud(out / name).points, expected(read_cloud(scans / name).points), atol=2e-6)
    np.testing.assert_array_equal(np.load(out / "b.npy")[:, 3], np.arange(300))  # the extra column survives


def test_not_recursive_and_globs(scans, tmp_path):
    assert main([str(scans), "-o", str(tmp_path / "o1"), "-q"]) == EXIT_OK
    assert not (tmp_path / "o1" / "sub").exists()
    assert main([str(scans / "*.xyz"), str(scans / "sub" / "*.ply"), "-o", str(tmp_path / "o2"), "-q"]) == EXIT_OK
    assert sorted(p.name for p in (tmp_path / "o2").iterdir()) == ["a.xyz", "c.ply"]


def test_corrupt_file_among_good_ones(scans, tmp_path):
    (scans / "broken.xyz").write_text("1 2 3\n4 five 6\n")
    (scans / "nan.npy").write_bytes(b"")
    before = digests(scans)
    report = tmp_path / "report.json"
    code = main([str(scans), "-r", "-o", str(tmp_path / "out"), "--report", str(report), "-q"])
    assert code == EXIT_FAILED
    records = {Path(r["path"]).name: r for r in read_report(report)}
    assert records["broken.xyz"]["status"] == "failed" and "non-numeric" in records["broken.xyz"]["error"]
    assert records["nan.npy"]["status"] == "failed" and records["nan.npy"]["error"]
    assert all(records[n]["status"] == "done" and records[n]["points"] > 0 for n in ("a.xyz", "b.npy", "c.ply"))
    assert {"path", "status", "points", "seconds", "error"} <= set(records["a.xyz"])
    assert (tmp_path / "out" / "sub" / "c.ply").exists() and not (tmp_path / "out" / "broken.xyz").exists()
    assert digests(scans) == before  # inputs byte-identical


def test_report_says_what_the_filter_did_per_file(tmp_path, capsys):
    """--report: each record and a printed line give points, noise sigma in the file's units, k,
    passes and the correction; a cloud too small to filter says that it was not."""
    folder = tmp_path / "clouds"
    folder.mkdir()
    np.savetxt(folder / "tiny.xyz", np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    np.savetxt(folder / "a.xyz", noisy_sphere_array(5000, 0))  # sigma 0.01 on a unit sphere, dense enough to see it
    np.savetxt(folder / "big.xyz", 50.0 * noisy_sphere_array(5000, 0) + 1e3)
    report = tmp_path / "r.json"
    assert main([str(folder), "-o", str(tmp_path / "out"), "--report", str(report), "--preset", "auto"]) == EXIT_OK
    records = {Path(r["path"]).name: r for r in read_report(report)}
    small, big = records["a.xyz"], records["big.xyz"]
    assert small["k"] in PRESETS_AUTO_CANDIDATES and small["passes"] >= 1 and small["bias_correction"] is True
    assert small["noise"] == pytest.approx(0.01, rel=0.15)
    assert big["noise"] == pytest.approx(50 * small["noise"], rel=0.02) and big["k"] == small["k"]
    assert records["tiny.xyz"] | {"seconds": 0} == records["tiny.xyz"] | {
        "k": None,
        "passes": 0,
        "noise": None,
        "bias_correction": False,
        "seconds": 0,
    }
    err = capsys.readouterr().err
    assert (
        f"a.xyz: 5,000 points, noise sigma ~ {small['noise']:.3g}, k {small['k']}, {small['passes']} pass(es), bias "
        "correction applied" in err
    )
    assert (
        main([str(folder / "a.xyz"), "-o", str(tmp_path / "o2"), "--report", str(tmp_path / "r2.json"), "--k", "12"])
        == EXIT_OK
    )
    assert read_report(tmp_path / "r2.json")[0]["k"] == 12  # a fixed k is reported as given


def test_preview_writes_a_picture_per_file_beside_nothing_else(scans, tmp_path):
    from rpca_torch.render import is_blank

    out, pictures = tmp_path / "out", tmp_path / "pictures"
    assert main([str(scans), "-r", "-o", str(out), "--preview", str(pictures), "-q"]) == EXIT_OK
    written = sorted(str(p.relative_to(pictures)) for p in pictures.rglob("*") if p.is_file())
    assert written == ["a.xyz.png", "b.npy.png", "sub/c.ply.png"]  # no temporaries left
    assert not any(is_blank(pictures / name) for name in written)
    (tmp_path / "file").write_text("")
    assert (
        main([str(scans / "a.xyz"), "-o", str(tmp_path / "o2"), "--preview", str(tmp_path / "file"), "-q"])
        == EXIT_USAGE
    )
    assert not (tmp_path / "o2").exists()  # refused before any file is written


def test_refuses_an_inputs_folder_unless_overwrite(scans, tmp_path):
    before = digests(scans)
    assert main([str(scans / "a.xyz"), "-o", str(scans), "-q"]) == EXIT_USAGE
    report = tmp_path / "r.json"
    assert main([str(scans / "a.xyz"), "-o", str(scans), "--overwrite", "--report", str(report), "-q"]) == EXIT_FAILED
    assert "replace an input" in read_report(report)[0]["error"]
    assert digests(scans) == before
    assert main([str(scans / "a.xyz"), "-o", str(scans), "--overwrite", "--format", "ply", "-q"]) == EXIT_OK
    assert (scans / "a.ply").exists()


def test_existing_outputs(scans, tmp_path):
    out, report = tmp_path / "out", tmp_path / "r.json"
    assert main([str(scans / "a.xyz"), "-o", str(out), "-q"]) == EXIT_OK
    stamp = (out / "a.xyz").stat().st_mtime_ns
    assert main([str(scans / "a.xyz"), "-o", str(out), "-q"]) == EXIT_FAILED  # neither flag: never replaced silently
    assert main([str(scans / "a.xyz"), "-o", str(out), "--skip-existing", "--report", str(report), "-q"]) == EXIT_OK
    assert read_report(report)[0]["status"] == "skipped" and (out / "a.xyz").stat().st_mtime_ns == stamp
    assert main([str(scans / "a.xyz"), "-o", str(out), "--overwrite", "-q"]) == EXIT_OK


def test_options_reach_the_filter(scans, tmp_path):
    out = tmp_path / "out"
    args = [
        str(scans / "a.xyz"),
        "-o",
        str(out),
        "-q",
        "--k",
        "10",
        "--no-bias-correction",
        "--weighting",
        "uniform",
        "--no-shift",
        "--dtype",
        "float64",
    ]
    assert main(args) == EXIT_OK
    points = read_cloud(scans / "a.xyz").points
    centre = (points.max(0) + points.min(0)) / 2
    ref = (
        rpca_denoise(
            torch.as_tensor(points - centre), 10, bias_correction=False, weighting="uniform", shift=False
        ).points.numpy()
        + centre
    )
    np.testing.assert_allclose(read_cloud(out / "a.xyz").points, ref, atol=1e-12)


def test_spread_reaches_the_filter_and_is_refused_where_it_cannot_run(scans, tmp_path, capsys):
    points = read_cloud(scans / "a.xyz").points
    centre = (points.max(0) + points.min(0)) / 2
    common = [str(scans / "a.xyz"), "-o", str(tmp_path / "out"), "-q"]
    assert main([*common, "--spread", "3", "--dtype", "float64"]) == EXIT_OK
    ref = rpca_denoise(torch.as_tensor(points - centre), 16, spread=3).points.numpy() + centre
    np.testing.assert_allclose(read_cloud(tmp_path / "out" / "a.xyz").points, ref, atol=1e-12)
    for bad in (["--spread", "-1"], ["--spread", "2", "--seamless"], ["--preset", "learned", "--spread", "2"]):
        with pytest.raises(SystemExit) as stop:
            main([*common, "--overwrite", *bad])
        assert stop.value.code == EXIT_USAGE
        assert "--spread" in capsys.readouterr().err


def test_preset_auto_chooses_k_and_passes(scans, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(scans / "a.xyz"), "-o", str(out), "-q", "--preset", "auto", "--dtype", "float64"]) == EXIT_OK
    points = read_cloud(scans / "a.xyz").points
    centre = (points.max(0) + points.min(0)) / 2
    ref = rpca_denoise(torch.as_tensor(points - centre), "auto", iterations="auto").points.numpy() + centre
    np.testing.assert_allclose(read_cloud(out / "a.xyz").points, ref, atol=1e-9)
    for bad in (["--k", "x"], ["--k", "2"], ["--iterations", "0"]):
        with pytest.raises(SystemExit) as stop:
            main([str(scans / "a.xyz"), "-o", str(out), "-q", *bad])
        assert stop.value.code == EXIT_USAGE
    assert "--k" in capsys.readouterr().err


def test_a_known_noise_goes_to_k_auto(scans, tmp_path, capsys):
    """--noise: the sigma --k auto chooses with, as --report says; refused where nothing would use it."""
    points = read_cloud(scans / "a.xyz").points
    centre = (points.max(0) + points.min(0)) / 2
    out, report = tmp_path / "out", tmp_path / "r.json"
    common = [str(scans / "a.xyz"), "-o", str(out), "-q", "--dtype", "float64"]
    assert main([*common, "--preset", "auto", "--noise", "0.02", "--report", str(report)]) == EXIT_OK
    ref = rpca_denoise(torch.as_tensor(points - centre), **PRESETS["auto"], noise=0.02).points.numpy() + centre
    np.testing.assert_allclose(read_cloud(out / "a.xyz").points, ref, atol=1e-9)
    assert read_report(report)[0]["noise"] == 0.02
    for bad in (
        ["--noise", "0.02"],
        ["--preset", "auto", "--noise", "0"],
        ["--preset", "learned", "--k", "48", "--noise", "0.02"],
    ):
        with pytest.raises(SystemExit) as stop:
            main([*common, "--overwrite", *bad])
        assert stop.value.code == EXIT_USAGE
    assert "--noise" in capsys.readouterr().err


def test_preset_sharp_and_its_angle(scans, tmp_path, capsys):
    points = read_cloud(scans / "a.xyz").points
    centre = (points.max(0) + points.min(0)) / 2
    for extra, angle in (([], PRESETS["sharp"]["sharpness_angle"]), (["--sharpness-angle", "35"], 35.0)):
        out = tmp_path / f"out{angle}"
        assert (
            main([str(scans / "a.xyz"), "-o", str(out), "-q", "--preset", "sharp", "--dtype", "float64", *extra])
            == EXIT_OK
        )
        options = {**PRESETS["sharp"], "sharpness_angle": angle}
        ref = rpca_denoise(torch.as_tensor(points - centre), **options).points.numpy() + centre
        np.testing.assert_allclose(read_cloud(out / "a.xyz").points, ref, atol=1e-9)
    for bad in ("0", "90", "x"):
        with pytest.raises(SystemExit) as stop:
            main([str(scans / "a.xyz"), "-o", str(tmp_path / "bad"), "-q", "--sharpness-angle", bad])
        assert stop.value.code == EXIT_USAGE
    assert "--sharpness-angle" in capsys.readouterr().err


def test_preset_learned_runs_the_shipped_net(scans, tmp_path, capsys):
    """RPCANet.pretrained() on the file in its unit frame, its size chosen (or --k's, or chosen with --noise's
    sigma, in the file's units); the filter's options refused."""
    points = read_cloud(scans / "a.xyz").points
    centre, radius = unit_frame(points.min(0), points.max(0))
    unit = torch.as_tensor((points - centre) / radius)
    for run, (extra, k, noise) in enumerate(
        (([], "auto", None), (["--k", "24"], 24, None), (["--noise", "0.02"], "auto", 0.02))
    ):
        out, report = tmp_path / f"out{run}", tmp_path / f"report{run}.json"
        command = [str(scans / "a.xyz"), "-o", str(out), "-q", "--preset", "learned", "--dtype", "float64"]
        assert main([*command, "--report", str(report), *extra]) == EXIT_OK
        net = RPCANet.pretrained(k, noise=None if noise is None else noise / radius)
        with torch.no_grad():
            ref = net(unit).numpy() * radius + centre
            size = int(net._chosen_sizes(unit[None], torch.tensor([len(unit)]))[0]) if k == "auto" else k
        np.testing.assert_allclose(read_cloud(out / "a.xyz").points, ref, atol=1e-9)
        (record,) = read_report(report)
        assert (record["k"], record["passes"], record["bias_correction"]) == (size, NET_ITERATIONS, False)
        if noise is None:
            assert 0 < record["noise"] < radius
        else:
            assert record["noise"] == pytest.approx(noise)
    for bad in (["--iterations", "2"], ["--sharpness-angle", "30"], ["--no-shift"], ["--weighting", "uniform"]):
        with pytest.raises(SystemExit) as stop:
            main([str(scans / "a.xyz"), "-o", str(tmp_path / "bad"), "-q", "--preset", "learned", *bad])
        assert stop.value.code == EXIT_USAGE
        assert f"only --k and --noise apply, not {bad[0]}" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_every_preset_option_has_a_flag():
    assert all(set(options) <= set(PRESET_OPTIONS) for options in PRESETS.values())


def test_format_normals_batches_and_workers(scans, tmp_path):
    single, batched = tmp_path / "single", tmp_path / "batched"
    assert main([str(scans), "-r", "-o", str(single), "--format", "ply", "--normals", "-q"]) == EXIT_OK
    assert (
        main(
            [
                str(scans),
                "-r",
                "-o",
                str(batched),
                "--format",
                "ply",
                "--normals",
                "--batch-size",
                "3",
                "--workers",
                "2",
                "-q",
            ]
        )
        == EXIT_OK
    )
    for name in ("a.ply", "b.ply", "sub/c.ply"):
        a, b = read_cloud(single / name), read_cloud(batched / name)
        np.testing.assert_allclose(a.points, b.points, atol=1e-6)  # padding changes nothing
        assert a.normals is not None
        np.testing.assert_allclose(np.linalg.norm(a.normals, axis=1), 1.0, atol=1e-5)


def test_orient_turns_the_written_normals(tmp_path):
    """A sphere of radius 3 about (10, -5, 2), in file units: spectral and visibility outward, viewpoint towards
    its centre."""
    centre = np.array([10.0, -5.0, 2.0])
    np.savetxt(tmp_path / "s.xyz", 3 * noisy_sphere_array(2000, 0) + centre)
    common = [str(tmp_path / "s.xyz"), "--normals", "-q", "-o"]
    for outward in ("spectral", "visibility"):
        assert main([*common, str(tmp_path / outward), "--orient", outward]) == EXIT_OK
    assert main([*common, str(tmp_path / "view"), "--orient", "viewpoint", "--viewpoint", *map(str, centre)]) == EXIT_OK
    assert main([*common, str(tmp_path / "plain")]) == EXIT_OK
    view, plain = (read_cloud(tmp_path / name / "s.xyz") for name in ("view", "plain"))
    for outward in ("spectral", "visibility"):
        turned = read_cloud(tmp_path / outward / "s.xyz")
        np.testing.assert_array_equal(turned.points, plain.points)
        np.testing.assert_allclose(np.abs((turned.normals * plain.normals).sum(1)), 1.0, atol=1e-6)  # signs only
        assert ((turned.normals * (turned.points - centre)).sum(1) > 0).mean() >= 0.999
    assert ((view.normals * (centre - view.points)).sum(1) > 0).all()
    assert ((plain.normals * (plain.points - centre)).sum(1) > 0).mean() < 0.9  # the eigenvectors' own signs


def test_orient_is_refused_where_it_cannot_apply(scans, tmp_path, capsys):
    common = [str(scans / "a.xyz"), "-o", str(tmp_path / "out"), "-q"]
    for bad in (
        ["--orient", "spectral"],
        ["--normals", "--viewpoint", "0", "0", "1"],
        ["--normals", "--orient", "mst", "--viewpoint", "0", "0", "1"],
        ["--normals", "--orient", "mst", "--seamless"],
        ["--normals", "--orient", "viewpoint", "--viewpoint", "nan", "0", "1"],
        ["--normals", "--orient", "viewpoint", "--viewpoint", "0", "inf", "1", "--seamless"],
    ):
        with pytest.raises(SystemExit) as stop:
            main([*common, *bad])
        assert stop.value.code == EXIT_USAGE
        err = capsys.readouterr().err
        assert "--orient" in err or "--viewpoint takes finite coordinates" in err
    assert not (tmp_path / "out").exists()


def test_help_and_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "rpca_torch", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for option in (
        "--skip-existing",
        "--workers",
        "--batch-size",
        "--normals",
        "--format",
        "--preset",
        "(default: paper)",
        "16 for paper",
    ):
        assert option in out.stdout


def test_no_inputs_found(tmp_path):
    assert main([str(tmp_path / "*.xyz"), "-o", str(tmp_path / "out"), "-q"]) == EXIT_USAGE


def test_interrupted_run_then_skip_existing(tmp_path):
    """Kill a run part-way: every output present is complete, and --skip-existing finishes the rest."""
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    for i in range(40):
        np.save(src / f"cloud{i:02d}.npy", noisy_sphere_array(3000, i))
    proc = subprocess.Popen([sys.executable, "-m", "rpca_torch", str(src), "-o", str(out), "-q"])
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("cloud*.npy"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = sorted(out.glob("cloud*.npy"))
    assert 3 <= len(finished) < 40
    for path in finished:  # renamed into place only when complete
        np.testing.assert_allclose(np.load(path), expected(np.load(src / path.name)), atol=2e-6)
    report = tmp_path / "r.json"
    assert main([str(src), "-o", str(out), "--skip-existing", "--report", str(report), "-q"]) == EXIT_OK
    statuses = [r["status"] for r in read_report(report)]
    assert statuses.count("skipped") == len(finished) and statuses.count("done") == 40 - len(finished)
    assert len(list(out.glob("cloud*.npy"))) == 40


def test_torchrun_two_processes(scans, tmp_path):
    """Each file exactly once across two ranks; outputs identical to a one-process run."""
    for i in range(5):
        np.save(scans / f"extra{i}.npy", noisy_sphere_array(200 + 10 * i, 10 + i))
    report = tmp_path / "report.json"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "rpca_torch",
        str(scans),
        "-r",
        "-o",
        str(tmp_path / "multi"),
        "--report",
        str(report),
        "-q",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    records = read_report(report)
    assert len(records) == 8 and len({r["path"] for r in records}) == 8 and all(r["status"] == "done" for r in records)
    assert main([str(scans), "-r", "-o", str(tmp_path / "single"), "-q"]) == EXIT_OK
    multi, single = tmp_path / "multi", tmp_path / "single"
    files = sorted(p.relative_to(single) for p in single.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(multi) for p in multi.rglob("*") if p.is_file())
    for name in files:
        np.testing.assert_array_equal(read_cloud(multi / name).points, read_cloud(single / name).points)


def test_importing_main_runs_nothing(monkeypatch):
    """``import rpca_torch.__main__`` (doc generators, pkgutil.walk_packages) runs no command line."""
    import importlib

    monkeypatch.setattr(sys, "argv", ["rpca-denoise", "--no-such-option"])
    importlib.import_module("rpca_torch.__main__")


def test_max_tile_points_gives_the_whole_file_output_and_report(tmp_path, capsys):
    """--max-tile-points: a file past the limit is denoised tile by tile, batched with others or not, to the output
    and the report record of the untiled run; a file within it, as before."""
    folder = tmp_path / "clouds"
    folder.mkdir()
    np.savetxt(folder / "big.xyz", 5.0 * noisy_sphere_array(6000, 0) + 100.0)
    np.savetxt(folder / "small.xyz", noisy_sphere_array(500, 1))
    runs = {}
    for name, extra in (("whole", []), ("tiled", ["--max-tile-points", "1000", "--batch-size", "2"])):
        out, report = tmp_path / name, tmp_path / f"{name}.json"
        command = [str(folder), "-o", str(out), "--report", str(report), "--preset", "auto", "--normals", "-q"]
        assert main([*command, *extra]) == EXIT_OK
        records = {Path(r["path"]).name: r for r in read_report(report)}
        clouds = {file: read_cloud(out / file) for file in records}
        runs[name] = (
            {file: r | {"seconds": 0, "output": "", "noise": 0} for file, r in records.items()},
            records,
            clouds,
        )
    assert runs["tiled"][0] == runs["whole"][0]  # k, passes, correction, points, status
    assert runs["tiled"][0]["big.xyz"]["k"] in PRESETS_AUTO_CANDIDATES
    for file, want in runs["whole"][2].items():
        got = runs["tiled"][2][file]
        assert runs["tiled"][1][file]["noise"] == pytest.approx(runs["whole"][1][file]["noise"], rel=1e-3)
        # measured: the same bytes; the bounds allow sums taken in another order on another CPU
        np.testing.assert_allclose(got.points, want.points, rtol=0, atol=1e-6 * np.abs(want.points).max())
        np.testing.assert_allclose(np.abs(got.normals), np.abs(want.normals), rtol=0, atol=1e-4)
    common = [str(folder / "big.xyz"), "-o", str(tmp_path / "o"), "-q", "--max-tile-points"]
    for bad in (
        ["0"],
        ["1000", "--sharpness-angle", "20"],
        ["1000", "--spread", "2"],
        ["1000", "--preset", "learned"],
        ["1000", "--k", "16", "--iterations", "auto"],
        ["1000", "--k", "16", "--seamless"],
    ):
        with pytest.raises(SystemExit) as stop:
            main([*common, *bad])
        assert stop.value.code == EXIT_USAGE
        assert "--max-tile-points" in capsys.readouterr().err
