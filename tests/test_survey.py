"""Seamless surveys: tiles denoised as one cloud, here, over torchrun and on a Dask cluster."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import require_module

from rpca_torch.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, main
from rpca_torch.data.io import read_cloud, save_ply
from rpca_torch.data.scenes import terrain_scan, tile_index
from rpca_torch.options import AUTO_K_CANDIDATES
from rpca_torch.selection import CROP_PATCH_POINTS, CROP_PATCHES
from rpca_torch.survey import LocalExecutor, Survey, denoise_survey, denoise_tiles
from rpca_torch.tiling import exact_neighbours

PER_SIDE = 3  # 9 tiles


@pytest.fixture
def survey(tmp_path):
    """PLY tiles of a terrain with buildings: the middle one denser, one sparse, one empty, a point on a border.

    Returns the tiles' folder and each tile's points (N_i, 3), tile i written as t{i}.ply.
    """
    points = terrain_scan(9000, seed=3)
    which = tile_index(points, PER_SIDE)
    tiles = [points[which == i] for i in range(PER_SIDE**2)]
    denser = terrain_scan(12000, seed=4)
    tiles[4] = np.concatenate([tiles[4], denser[tile_index(denser, PER_SIDE) == 4]])
    tiles[7] = tiles[7][: len(tiles[7]) // 4]
    tiles[2] = tiles[2][:0]
    border = tiles[1][:1].copy()
    border[0, 0] = tiles[0][:, 0].max()  # in tile 1, exactly on tile 0's bound
    tiles[1] = np.concatenate([tiles[1], border])
    folder = tmp_path / "tiles"
    folder.mkdir()
    for i, tile in enumerate(tiles):
        save_ply(folder / f"t{i}.ply", torch.from_numpy(tile))
    return folder, tiles


def merged_run(tmp_path, tiles, *flags):
    """The command line on the tiles merged into one file: the points of each tile, in tile order."""
    merged = tmp_path / "merged"
    merged.mkdir(exist_ok=True)
    save_ply(merged / "all.ply", torch.from_numpy(np.concatenate(tiles)))
    assert main([str(merged / "all.ply"), "-o", str(tmp_path / "merged_out"), "-q", "--overwrite", *flags]) == EXIT_OK
    out = read_cloud(tmp_path / "merged_out" / "all.ply").points
    return np.split(out, np.cumsum([len(t) for t in tiles])[:-1])


def outputs(folder, count):
    return [read_cloud(folder / f"t{i}.ply", allow_empty=True).points for i in range(count)]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_seamless_equals_the_merged_survey_and_per_file_does_not(survey, tmp_path, dtype):
    folder, tiles = survey
    expected = merged_run(tmp_path, tiles, "--dtype", dtype)
    assert main([str(folder), "-o", str(tmp_path / "seamless"), "--seamless", "-q", "--dtype", dtype]) == EXIT_OK
    scale = np.abs(np.concatenate(tiles)).max()
    for got, want, tile in zip(outputs(tmp_path / "seamless", len(tiles)), expected, tiles, strict=True):
        assert got.shape == tile.shape
        # measured: identical bits in both precisions on this scene; the bound allows sums taken in another order
        np.testing.assert_allclose(got, want, rtol=0, atol=(1e-13 if dtype == "float64" else 1e-6) * scale)
    assert not list((tmp_path / "seamless").glob(".rpca-seamless*")), "the work folder is removed"
    # the same tiles file by file (the empty one fails): seams, far beyond the bound above
    assert main([str(folder), "-o", str(tmp_path / "per_file"), "-q", "--dtype", dtype]) == EXIT_FAILED
    for i in (0, 4, 7):
        assert np.abs(read_cloud(tmp_path / "per_file" / f"t{i}.ply").points - expected[i]).max() > 1e-4 * scale


def report_decisions(path):
    """Each record's (k, passes, bias_correction, noise) from a --report file, by file name."""
    records = [json.loads(line) for line in path.read_text().splitlines()]
    return {Path(r["path"]).name: (r["k"], r["passes"], r["bias_correction"], r["noise"]) for r in records}


@pytest.mark.parametrize("points", [9000, CROP_PATCHES * CROP_PATCH_POINTS + 3000])
def test_seamless_preset_auto_chooses_once_what_the_merged_survey_gets(tmp_path, points):
    """--preset auto: one size and pass count for the whole survey, the merged survey's own (on its crop past
    CROP_PATCHES x CROP_PATCH_POINTS points, found tile by tile), so the outputs are the merged run's."""
    cloud = terrain_scan(points, seed=5)
    which = tile_index(cloud, 2)
    tiles = [cloud[which == i] for i in range(4)]
    folder = tmp_path / "tiles"
    folder.mkdir()
    for i, tile in enumerate(tiles):
        save_ply(folder / f"t{i}.ply", torch.from_numpy(tile))
    report = tmp_path / "merged.json"
    expected = merged_run(tmp_path, tiles, "--preset", "auto", "--report", str(report))
    (merged,) = report_decisions(report).values()
    command = [str(folder), "-o", str(tmp_path / "seamless"), "--seamless", "-q", "--preset", "auto"]
    assert main([*command, "--report", str(tmp_path / "seamless.json")]) == EXIT_OK
    decisions = report_decisions(tmp_path / "seamless.json")
    assert {d[:3] for d in decisions.values()} == {merged[:3]} and merged[0] in AUTO_K_CANDIDATES
    scale = np.abs(cloud).max()
    for got, want in zip(outputs(tmp_path / "seamless", len(tiles)), expected, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * scale)


def test_the_survey_crop_found_tile_by_tile_is_the_merged_clouds(tmp_path, monkeypatch):
    """The trials see the crop rpca_torch.selection.crop takes of the merged survey, point for point."""
    import rpca_torch.survey as survey_module
    from rpca_torch.auto import padded_crops
    from rpca_torch.survey import unit_frame

    cloud = terrain_scan(CROP_PATCHES * CROP_PATCH_POINTS + 3000, seed=6)
    which = tile_index(cloud, 3)
    tiles = [cloud[which == i] for i in range(9)]
    seen = []
    monkeypatch.setattr(
        survey_module, "settings_on_crops", lambda *args: seen.append(args) or (torch.tensor([16]), torch.tensor([1]))
    )
    tiles_io = [(tmp_path / f"t{i}.npy", tmp_path / "out" / f"t{i}.npy") for i in range(9)]
    for (path, _), tile in zip(tiles_io, tiles, strict=True):
        np.save(path, tile)
    denoise_tiles(tiles_io, "auto", work_dir=tmp_path, iterations="auto")
    merged = np.concatenate(tiles)
    centre, radius = unit_frame(merged.min(0), merged.max(0))
    x = torch.as_tensor((merged - centre) / radius, dtype=torch.float32)[None]
    crops, lengths, counted = padded_crops(x, torch.tensor([len(merged)]))
    got_crops, got_lengths, got_counted, whole, _ = seen[0]
    assert torch.equal(got_crops, crops) and torch.equal(got_counted, counted) and torch.equal(got_lengths, lengths)
    assert not bool(whole[0]) and int(lengths[0]) < len(merged)


def test_seamless_normals_face_the_viewpoint_as_the_merged_survey_does(survey, tmp_path):
    """--orient viewpoint turns each normal on its own, so the tiles' normals are the merged survey's, turned alike."""
    folder, tiles = survey
    scanner = np.array([0.5, 0.5, 2.0])
    facing = ["--normals", "--orient", "viewpoint", "--viewpoint", *map(str, scanner)]
    merged_run(tmp_path, tiles, *facing)
    want = np.split(read_cloud(tmp_path / "merged_out" / "all.ply").normals, np.cumsum([len(t) for t in tiles])[:-1])
    for name, flags in (("turned", facing), ("plain", ["--normals"])):
        assert main([str(folder), "-o", str(tmp_path / name), "--seamless", "-q", *flags]) == EXIT_OK
    checked = 0
    for i, tile in enumerate(tiles):
        if not len(tile):
            continue
        turned, plain = (read_cloud(tmp_path / name / f"t{i}.ply") for name in ("turned", "plain"))
        towards = scanner - turned.points
        cosine = (turned.normals * towards).sum(1) / np.linalg.norm(towards, axis=1)
        assert (cosine >= -1e-6).all()  # every one faces the scanner (the written values round)
        np.testing.assert_allclose(np.abs((turned.normals * plain.normals).sum(1)), 1.0, atol=1e-5)  # signs only
        decided = np.abs(cosine) > 1e-3  # where a rounding cannot flip the rule, the merged survey's very normals
        np.testing.assert_allclose(turned.normals[decided], want[i][decided], atol=1e-5)
        checked += int(decided.sum())
    assert checked > 0.99 * sum(len(t) for t in tiles)
    assert (np.concatenate(want)[:, 2] > 0).mean() > 0.9  # the ground and roofs face up, to the scanner


@pytest.mark.parametrize(
    "arguments, message",
    [
        (dict(normals=True, orient="spectral"), "only towards a viewpoint"),
        (dict(orient="viewpoint"), "needs normals=True"),
        (dict(normals=True, viewpoint=(0, 0, 1)), "needs that orient"),
        (dict(normals=True, orient="viewpoint", viewpoint=(0, 1)), "3 finite coordinates"),
        (dict(normals=True, orient="viewpoint", viewpoint=(0, 0, float("nan"))), "3 finite coordinates"),
    ],
)
def test_denoise_tiles_refuses_an_orientation_it_cannot_give(survey, tmp_path, arguments, message):
    folder, _ = survey
    with pytest.raises(ValueError, match=message):
        denoise_tiles([(folder / "t0.ply", tmp_path / "t0.ply")], work_dir=tmp_path, **arguments)
    assert not (tmp_path / "t0.ply").exists()


def test_halo_search_equals_the_whole_cloud_search(survey):
    """exact_neighbours finds, for a corner tile and the sparse one, what a search of the whole survey finds."""
    from scipy.spatial import cKDTree

    _, tiles = survey
    everything = np.concatenate(tiles)

    def region(lowest, highest):
        inside = np.flatnonzero(((everything >= lowest) & (everything <= highest)).all(1))
        return everything[inside], inside

    for tile in (tiles[0], tiles[7]):
        want = cKDTree(everything).query(tile, k=16)[1]
        for library in ("kdtree", "pykdtree"):
            if library == "pykdtree":
                require_module("pykdtree")
            for guess in (None, 1e-9, 10.0):  # an estimate, far too small, far too large: the same neighbours
                ids, _, _ = exact_neighbours(tile, region, 16, library, guess)
                np.testing.assert_array_equal(np.sort(ids.numpy(), 1), np.sort(want, 1))


def las_tiles(folder, tiles):
    """The tiles as LAS 1.4 files with intensity and classification (0.1 µm quanta), tile i as t{i}.las."""
    import laspy

    folder.mkdir()
    for i, tile in enumerate(tiles):
        header = laspy.LasHeader(point_format=6, version="1.4")
        header.scales, header.offsets = [1e-7] * 3, [0.0] * 3
        las = laspy.LasData(header)
        las.x, las.y, las.z = tile[:, 0], tile[:, 1], tile[:, 2]
        las.intensity = np.arange(len(tile), dtype=np.uint16)
        las.classification = np.full(len(tile), 2 + i % 3, dtype=np.uint8)
        las.write(str(folder / f"t{i}.las"))


def test_las_tiles_keep_their_attributes_and_an_empty_tile_stays_empty(survey, tmp_path):
    require_module("laspy")
    _, tiles = survey
    las_tiles(tmp_path / "las", tiles)
    report = tmp_path / "report.jsonl"
    out = tmp_path / "out"
    assert main([str(tmp_path / "las"), "-o", str(out), "--seamless", "--normals", "--report", str(report), "-q"]) == 0
    records = [__import__("json").loads(line) for line in report.read_text().splitlines()]
    assert [r["points"] for r in records] == [len(t) for t in tiles]
    assert all(r["status"] == "done" and r["k"] == 16 and r["passes"] == 1 for r in records)
    # each tile's noise sigma, estimated as for one file: the scene's 0.002 (measured 0.0018-0.0022)
    noise = [r["noise"] for i, r in enumerate(records) if len(tiles[i])]
    assert all(0.001 < n < 0.003 for n in noise) and records[2]["noise"] is None
    for i, tile in enumerate(tiles):
        source, written = read_cloud(tmp_path / "las" / f"t{i}.las", True), read_cloud(out / f"t{i}.las", True)
        assert written.points.shape == tile.shape
        np.testing.assert_array_equal(written.source.intensity, source.source.intensity)
        np.testing.assert_array_equal(written.source.classification, source.source.classification)
        if len(tile):
            assert np.abs(written.points - source.points).max() > 0
            np.testing.assert_allclose(np.linalg.norm(written.normals, axis=1), 1, atol=1e-6)


def test_an_unreadable_tile_fails_alone(survey, tmp_path):
    folder, tiles = survey
    (folder / "t8.ply").write_bytes(b"ply\nformat nonsense\n")
    code = main([str(folder), "-o", str(tmp_path / "out"), "--seamless", "-q", "--report", str(tmp_path / "r")])
    assert code == EXIT_FAILED
    records = [__import__("json").loads(line) for line in (tmp_path / "r").read_text().splitlines()]
    assert [r["status"] for r in records] == ["done"] * 8 + ["failed"]
    assert "cannot read" in records[8]["error"] and not (tmp_path / "out" / "t8.ply").exists()
    # the others are the survey without that tile
    expected = merged_run(tmp_path, tiles[:8])
    for got, want in zip(outputs(tmp_path / "out", 8), expected, strict=True):
        np.testing.assert_array_equal(got, want)


def test_a_failed_pass_stops_the_run_and_writes_nothing(survey, tmp_path, monkeypatch):
    import rpca_torch.survey as survey_module

    folder, _ = survey
    real = survey_module.filter_tile

    def failing(survey, frame, bounds, wave, tile, halo):  # filter_tile's signature
        if tile == 4:
            raise MemoryError("out of memory")
        return real(survey, frame, bounds, wave, tile, halo)

    monkeypatch.setattr(survey_module, "filter_tile", failing)
    out = tmp_path / "out"
    assert main([str(folder), "-o", str(out), "--seamless", "-q", "--report", str(tmp_path / "r")]) == EXIT_FAILED
    assert not any(p.is_file() for p in out.rglob("*")), "no tile is written, no work file is left"
    records = [__import__("json").loads(line) for line in (tmp_path / "r").read_text().splitlines()]
    assert all(r["status"] == "failed" and "t4.ply failed in pass 1: MemoryError" in r["error"] for r in records)


def test_skip_existing_tiles_still_lend_their_points(survey, tmp_path):
    folder, tiles = survey
    out = tmp_path / "out"
    assert main([str(folder), "-o", str(out), "--seamless", "-q"]) == EXIT_OK
    first = outputs(out, len(tiles))
    (out / "t5.ply").unlink()
    (out / "t4.ply").write_bytes(b"left alone")
    assert main([str(folder), "-o", str(out), "--seamless", "-q", "--skip-existing"]) == EXIT_OK
    assert (out / "t4.ply").read_bytes() == b"left alone"
    np.testing.assert_array_equal(read_cloud(out / "t5.ply").points, first[5])


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--iterations", "auto"], "needs --k auto or an integer --iterations"),
        (["--preset", "auto", "--k", "16"], "needs --k auto or an integer --iterations"),
        (["--preset", "sharp", "--k", "16"], "no --sharpness-angle"),
        (["--knn-backend", "grid"], "searches its halos with a k-d tree"),
        (["--batch-size", "4"], "--batch-size, --workers, --preview"),
    ],
)
def test_refuses_what_a_survey_cannot_run_exactly(survey, tmp_path, capsys, flags, message):
    folder, _ = survey
    with pytest.raises(SystemExit) as stop:
        main([str(folder), "-o", str(tmp_path / "out"), "--seamless", *flags])
    assert stop.value.code == EXIT_USAGE and message in capsys.readouterr().err


def test_survey_smaller_than_a_neighbourhood_passes_through(tmp_path):
    """Two points in all: fewer than the dimensions, written back as they are (as rpca_denoise does)."""
    for i, p in enumerate([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]):
        save_ply(tmp_path / "in" / f"t{i}.ply", torch.tensor([p], dtype=torch.float64))
    survey = Survey(
        tuple((tmp_path / "in" / f"t{i}.ply", tmp_path / "out" / f"t{i}.ply") for i in range(2)),
        tmp_path / "work",
        16,
        __import__("rpca_torch").DenoiseOptions(),
        "float32",
        "cpu",
        False,
    )
    records = denoise_survey(survey, LocalExecutor(), [True, True])
    assert [r.error for r in records] == [None, None]
    np.testing.assert_array_equal(read_cloud(tmp_path / "out" / "t1.ply").points, [[1.0, 1.0, 1.0]])


@pytest.fixture(scope="module")
def cluster():
    """A Dask cluster of 2 worker processes, one thread each, on this machine."""
    require_module("distributed")
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        yield cluster


def test_dask_cluster_equals_the_local_run(survey, tmp_path, cluster):
    folder, tiles = survey
    assert main([str(folder), "-o", str(tmp_path / "local"), "--seamless", "-q"]) == EXIT_OK
    flags = ["--scheduler", cluster.scheduler_address, "-q"]
    assert main([str(folder), "-o", str(tmp_path / "dask"), "--seamless", *flags]) == EXIT_OK
    for got, want in zip(outputs(tmp_path / "dask", len(tiles)), outputs(tmp_path / "local", len(tiles)), strict=True):
        np.testing.assert_array_equal(got, want)
    # without --seamless: one task per file, each file as the local per-file run writes it
    assert main([str(folder), "-o", str(tmp_path / "files_dask"), *flags]) == EXIT_FAILED  # the empty tile
    assert main([str(folder), "-o", str(tmp_path / "files_local"), "-q"]) == EXIT_FAILED
    for i in (0, 4):
        name = f"t{i}.ply"
        assert (tmp_path / "files_dask" / name).read_bytes() == (tmp_path / "files_local" / name).read_bytes()


def test_a_worker_killed_mid_run_loses_nothing(tmp_path, cluster):
    """SIGKILL to a worker while a pass runs: its tasks run again elsewhere; outputs equal a local run."""
    from distributed import Client

    points = terrain_scan(60000, seed=5)
    which = tile_index(points, 4)
    (tmp_path / "tiles").mkdir()
    for i in range(16):
        save_ply(tmp_path / "tiles" / f"t{i}.ply", torch.from_numpy(points[which == i]))
    assert main([str(tmp_path / "tiles"), "-o", str(tmp_path / "local"), "--seamless", "-q"]) == EXIT_OK
    with Client(cluster.scheduler_address) as client:
        pids = list(client.run(os.getpid).values())
    work = tmp_path / "work"
    work.mkdir()
    (work / "mine.txt").write_text("a user's file beside the run's work folder")
    killed = []

    def kill_when_a_pass_starts():
        deadline = time.monotonic() + 120
        while not (work / ".rpca-seamless" / "1").exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        os.kill(pids[0], signal.SIGKILL)
        killed.append(time.monotonic())

    killer = threading.Thread(target=kill_when_a_pass_starts)
    killer.start()
    report = tmp_path / "report.jsonl"
    flags = ["--seamless", "--scheduler", cluster.scheduler_address, "--work-dir", str(work), "--report", str(report)]
    code = main([str(tmp_path / "tiles"), "-o", str(tmp_path / "dask"), *flags, "-q"])
    finished = time.monotonic()
    killer.join()
    assert code == EXIT_OK and killed and killed[0] < finished
    with Client(cluster.scheduler_address) as client:  # tasks the scheduler took back from the dead worker
        retried = client.run_on_scheduler(
            lambda dask_scheduler: [t[0] for t in dask_scheduler.transition_log if t[1:3] == ("processing", "released")]
        )
    assert retried, "the kill came while the dead worker had tasks running"
    records = [__import__("json").loads(line) for line in report.read_text().splitlines()]
    assert len(records) == 16 and all(r["status"] == "done" for r in records)
    names = sorted(p.name for p in (tmp_path / "dask").iterdir())
    assert names == sorted(f"t{i}.ply" for i in range(16)), "no temporary left"
    assert list(work.iterdir()) == [work / "mine.txt"], "only the run's own work folder is removed"
    for i in range(16):
        name = f"t{i}.ply"
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()


def test_torchrun_two_processes_equal_one(survey, tmp_path):
    folder, tiles = survey
    assert main([str(folder), "-o", str(tmp_path / "one"), "--seamless", "-q"]) == EXIT_OK
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "rpca_torch"]
    cmd += [str(folder), "-o", str(tmp_path / "two"), "--seamless", "-q", "--report", str(tmp_path / "r")]
    done = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert len((tmp_path / "r").read_text().splitlines()) == len(tiles)
    for i in range(len(tiles)):
        name = f"t{i}.ply"
        assert (tmp_path / "two" / name).read_bytes() == (tmp_path / "one" / name).read_bytes()
