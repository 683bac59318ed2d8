"""A survey of tile files denoised as one cloud: each tile with a halo read from its neighbours.

LiDAR and photogrammetry surveys come as adjacent tiles. Denoised file by file, a point near a
border loses its neighbours in the next file and every border becomes a seam. Here the passes run
over the whole survey, tile by tile, as :func:`rpca_torch.rpca_denoise_tiled` runs them over one
large cloud, in waves of one task per tile:

1. stage: each tile's coordinates go to a work folder as .npy, and its exact bounds come back
   (from the points: a LAS header's bounds are not trusted, since a tool that did not update them
   would silently break the proof below). The bounds of all tiles give the survey's frame, the
   bounding box's centre and largest half-width, as the command line takes for one file.
2. pass s (the passes, then the bias correction's second pass): each tile reads the points of the
   previous wave inside its bounding box grown by a halo, from every tile whose bounds meet that
   box, and the halo grows until every point of the tile has its k-th neighbour within it
   (:func:`rpca_torch.tiling.exact_neighbours`). So its neighbourhoods are those of the merged
   survey, and so is the pass. Its new points go to the work folder, its new bounds come back.
3. write: each tile's file is written with its own points only, every attribute carried through.

The output equals the merged survey denoised in one piece (up to the order of exact distance ties
and the rounding of sums taken in another order: see docs/surveys.md for the measured difference).
A task holds one tile and its halo. Tasks read and write only files, each written to a temporary
and renamed, so a task run again after its worker died rewrites the same bytes and no reader sees a
partial file. The waves run here (:class:`LocalExecutor`), over the processes of torchrun
(:class:`TorchrunExecutor`) or on a Dask cluster (:class:`DaskExecutor`): all tasks of a wave may
run at once.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from .auto import settings_on_crops
from .data.io import read_cloud, replaced_atomically, write_cloud
from .neighbors import self_first, spatial_order
from .normals import orient_normals
from .options import OPTION_NAMES, DenoiseOptions, DenoisePlan
from .passes import bias_corrected, rpca_pass, stepped
from .selection import CROP_CORE_SHARE, CROP_PATCH_POINTS, CROP_PATCHES, RECORRUPTION_SEED, noise_sigma
from .tiling import exact_neighbours, refuse_untileable, tree_library

# The folder a run makes in its work_dir, and removes at the end (never the work_dir itself).
WORK_FOLDER = ".rpca-seamless"
# (lowest (3,), highest (3,)) of a tile's points in one wave, None for a tile without points.
Bounds = tuple[np.ndarray, np.ndarray] | None
# A task's outcome: (its result, None), or (None, why it failed).
Outcome = tuple[Any, str | None]


class Executor(Protocol):
    """Runs a wave: ``map(function, argument tuples)`` -> each task's :data:`Outcome`, in order."""

    def map(self, function: Callable, arguments: Sequence[tuple]) -> list[Outcome]:
        """Each task's outcome, in order."""
        ...


@dataclass(frozen=True)
class Survey:
    """What every task of a seamless run needs (small: it travels with each task).

    tiles: (source, target) paths, one pair per tile; work: the folder of the waves' points
    (shared by every worker); k: the neighbourhood size; options: the filter's options;
    dtype: "float32" or "float64", the compute precision; device: where the filter runs;
    normals: also write the last pass's normals; facing: the point (3,), in the files' units, that
    they are turned towards (``orient_normals``' "viewpoint", per point, so tiles agree), None: the
    fits' own signs.
    """

    tiles: tuple[tuple[Path, Path], ...]
    work: Path
    k: int | str  # "auto" until :func:`_chosen` fixes it
    options: DenoiseOptions
    dtype: str
    device: str
    normals: bool
    facing: tuple[float, ...] | None = None

    @property
    def waves(self) -> int:
        """The passes after the stage: the iterations, then the bias correction's pass."""
        return self.options.iterations + bool(self.options.bias_correction)


@dataclass(frozen=True)
class Frame:
    """The survey's unit frame, centre (3,) and radius, and its total number of points."""

    centre: np.ndarray
    radius: float
    points: int


def unit_frame(lowest: np.ndarray, highest: np.ndarray) -> tuple[np.ndarray, float]:
    """Bounding-box centre (3,) and largest half-width of the box lowest..highest (3,), without overflow."""
    radius = float((highest / 2 - lowest / 2).max())
    return lowest / 2 + highest / 2, radius if radius > 0 else 1.0


def _wave_path(survey: Survey, wave: int, tile: int) -> Path:
    return survey.work / str(wave) / f"{tile}.npy"


def _save(path: Path, array: np.ndarray) -> None:
    """Write array as .npy at path through a temporary renamed into place."""
    with replaced_atomically(path) as temporary, open(temporary, "wb") as file:
        np.save(file, array)


def _bounds(points: np.ndarray) -> Bounds:
    return (points.min(0).astype(np.float64), points.max(0).astype(np.float64)) if len(points) else None


def stage_tile(survey: Survey, tile: int) -> tuple[Bounds, int, float]:
    """Task: copy a tile's coordinates (N, 3) float64 to the work folder, in Z-order.

    Z-order keeps neighbourhoods close in memory, which makes the halo search and the passes'
    gathers about 2x faster; the order is saved beside them and undone by :func:`write_tile`.

    Returns:
        its bounds in the file's units, its number of points and the task's seconds.
    """
    began = time.perf_counter()
    points = read_cloud(survey.tiles[tile][0], allow_empty=True).points
    order = spatial_order(torch.from_numpy(points)[None], torch.tensor([len(points)]))[0].numpy() if len(points) else []
    _save(survey.work / "order" / f"{tile}.npy", np.asarray(order, dtype=np.int64))
    _save(_wave_path(survey, 0, tile), points[order])
    return _bounds(points), len(points), time.perf_counter() - began


def _in_frame(survey: Survey, frame: Frame, wave: int, points: np.ndarray) -> np.ndarray:
    """A wave's points (N, 3) in the frame and compute precision (the stage keeps the file's units).

    The command line's own conversion of a file: (points - centre) / radius in float64, then the
    compute dtype. It is monotone, so it maps a tile's bounds onto the bounds of its converted points.
    """
    if wave > 0:
        return points
    return ((points - frame.centre) / frame.radius).astype(survey.dtype)


def _region(survey: Survey, frame: Frame, wave: int, bounds: Sequence[Bounds], tile: int, own: np.ndarray):
    """The region function of :func:`exact_neighbours` over the survey's tiles in one wave.

    Rows of the tile's own points (n, 3) come first, then the points of every other tile whose
    bounds meet the box; ids are row numbers, so the tile's own points have ids 0..n-1.
    """
    converted = [None if b is None else tuple(_in_frame(survey, frame, wave, np.stack(b))) for b in bounds]
    loaded: dict[int, np.ndarray] = {}  # other tiles' points, float64, kept while the halo grows

    def region(lowest: np.ndarray, highest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = [own.astype(np.float64)]
        for other, box in enumerate(converted):
            if other == tile or box is None or (box[0] > highest).any() or (box[1] < lowest).any():
                continue
            if other not in loaded:
                points = np.load(_wave_path(survey, wave, other))
                loaded[other] = _in_frame(survey, frame, wave, points).astype(np.float64)
            points = loaded[other]
            parts.append(points[((points >= lowest) & (points <= highest)).all(1)])
        table = np.concatenate(parts)
        return table, np.arange(len(table))

    return region


def filter_tile(
    survey: Survey, frame: Frame, bounds: Sequence[Bounds], wave: int, tile: int, halo: float | None = None
) -> tuple[Bounds, float, float | None, float]:
    """Task: the tile's points after pass ``wave`` (1.. survey.waves), written to the work folder.

    Args:
        survey: the run.
        frame: the survey's frame.
        bounds: every tile's bounds in the previous wave (wave 0: the file's units).
        wave: the pass to run: 1..iterations are the passes, iterations + 1 the bias correction's.
        tile: which tile.
        halo: where its halo starts (from the previous pass), else an estimate.

    Returns:
        the tile's new bounds (in the frame), its largest k-th neighbour distance, its estimated
        noise sigma in the files' units (pass 1, else None) and the task's seconds.
    """
    began = time.perf_counter()
    o, dtype = survey.options, getattr(torch, survey.dtype)
    own = _in_frame(survey, frame, wave - 1, np.load(_wave_path(survey, wave - 1, tile)))
    region = _region(survey, frame, wave - 1, bounds, tile, own)
    k = min(survey.k, frame.points)
    library = tree_library(o.knn_backend)
    neighbours, found_in, farthest = exact_neighbours(own.astype(np.float64), region, k, library, halo)
    table = torch.from_numpy(found_in).to(survey.device, dtype)  # the float64 copies hold the dtype's values exactly
    neighbours = self_first(neighbours.to(survey.device), torch.arange(len(own), device=survey.device))
    # The tile's noise as the command line estimates a file's (its INFO record and --report).
    noise = float(noise_sigma(table[: len(own)])) * frame.radius if wave == 1 else None
    switches = (o.weighting, o.shift, o.shrink, o.eigen_solver, o.chunk_size, o.params)
    filtered, normals = rpca_pass(table, neighbours, *switches)
    current = table[: len(own)]
    if wave <= o.iterations:
        current = stepped(current, filtered, 1.0 if o.params.steps is None else o.params.steps[wave - 1])
    else:
        current = bias_corrected(current, filtered, o.params.bias)
    points = current.cpu().numpy()
    _save(_wave_path(survey, wave, tile), points)
    if wave == survey.waves:
        _save(survey.work / "normals" / f"{tile}.npy", normals.cpu().numpy())
    return _bounds(points), farthest, noise, time.perf_counter() - began


def write_tile(survey: Survey, frame: Frame, tile: int) -> tuple[int, float]:
    """Task: write the tile's file with its denoised points, every other attribute carried through.

    Returns:
        its number of points and the task's seconds.
    """
    began = time.perf_counter()
    source, target = survey.tiles[tile]
    cloud = read_cloud(source, allow_empty=True)
    normals = None
    if len(cloud.points) and frame.points >= 3:  # a survey of fewer points than dimensions passes through
        order = np.load(survey.work / "order" / f"{tile}.npy")
        denoised = np.empty_like(cloud.points)
        denoised[order] = np.load(_wave_path(survey, survey.waves, tile)).astype(np.float64) * frame.radius
        denoised += frame.centre
        if survey.normals:
            normals = np.empty_like(cloud.points)
            normals[order] = np.load(survey.work / "normals" / f"{tile}.npy")
    else:
        denoised = cloud.points
        normals = np.zeros_like(cloud.points) if survey.normals else None
    if not np.isfinite(denoised).all():
        raise OverflowError("the denoised coordinates exceed the float64 range")
    if normals is not None and survey.facing is not None:
        turned = orient_normals(
            torch.from_numpy(denoised), torch.from_numpy(normals), method="viewpoint", viewpoint=survey.facing
        )
        normals = turned.numpy()
    write_cloud(target, cloud, denoised, normals)
    return len(cloud.points), time.perf_counter() - began


def denoise_tiles(
    tiles: Sequence[tuple[str | Path, str | Path]],
    k: int = 16,
    *,
    work_dir: str | Path,
    dtype: str = "float32",
    device: str = "cpu",
    normals: bool = False,
    orient: str | None = None,
    viewpoint: Sequence[float] | None = None,
    executor: Executor | None = None,
    write: Sequence[bool] | None = None,
    **options: Any,
) -> list[TileRecord]:
    """Denoise the tile files of one survey as one cloud, writing each tile's own points.

    Args:
        tiles: (input path, output path) per tile, in any format :func:`rpca_torch.data.io.read_cloud` reads.
        k: the neighbourhood size: an integer, or "auto" (with ``iterations`` "auto" or an integer, and
            ``noise`` in the files' units): the size and passes k="auto" gives the merged survey in one
            piece, chosen once (:func:`survey_settings`), so no tile's differs from its neighbour's.
        work_dir: the folder in which the run makes its work folder, ``.rpca-seamless``, for the
            passes' points (12 or 24 bytes per point and pass; every worker of a cluster must see it
            at this path); only that folder is removed at the end.
        dtype: "float32" or "float64", the compute precision.
        device: where the filter runs.
        normals: also write the last pass's normals.
        orient: None (the fits' own signs) or "viewpoint": the written normals turned towards
            ``viewpoint``, as :func:`rpca_torch.orient_normals` turns them, point by point (so tiles
            agree); the orientations that follow neighbours would stop at a tile's border.
        viewpoint: (3,) the point they face, in the files' units, a scanner's position (default: the origin).
        executor: :class:`LocalExecutor` (the default), :class:`TorchrunExecutor` or :class:`DaskExecutor`.
        write: per tile, whether to write its output (default all; False: its points serve as halo only).
        **options: the options of :func:`rpca_torch.rpca_denoise`, less those a tile cannot run exactly
            (refused with the reason, as :func:`rpca_torch.rpca_denoise_tiled` refuses them) and
            recompute_knn=False (every pass searches afresh).

    Returns:
        one :class:`TileRecord` per tile, in order.
    """
    if isinstance(k, str) and k != "auto":
        raise ValueError(
            f"denoise_tiles takes an integer k or 'auto', got {k!r}: a size chosen per point would leave seams"
        )
    plan = DenoisePlan.validated(k=k, **options)
    o = plan.options
    refuse_untileable(o, "denoise_tiles", plan.k_mode)
    if not o.recompute_knn:
        raise ValueError("denoise_tiles cannot take recompute_knn=False: each pass searches its halo afresh")
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    facing = _facing(normals, orient, viewpoint)
    absolute = tuple((Path(os.path.abspath(a)), Path(os.path.abspath(b))) for a, b in tiles)
    work = Path(os.path.abspath(work_dir)) / WORK_FOLDER
    survey = Survey(absolute, work, k, o, dtype, str(device), normals, facing)
    return denoise_survey(survey, executor or LocalExecutor(), [True] * len(tiles) if write is None else write)


def _facing(normals: bool, orient: str | None, viewpoint: Sequence[float] | None) -> tuple[float, ...] | None:
    """:func:`denoise_tiles`' orientation checked: the point (3,) the normals face, or None."""
    if orient not in (None, "viewpoint"):
        raise ValueError(
            f"denoise_tiles orients normals only towards a viewpoint, got orient={orient!r}: {orient!r} follows "
            "each point's neighbours, which a tile's border cuts off; orient the merged points' normals instead"
        )
    if orient is not None and not normals:
        raise ValueError("orient turns the written normals: it needs normals=True")
    if viewpoint is not None and orient is None:
        raise ValueError("viewpoint is the point orient='viewpoint' turns the normals towards: it needs that orient")
    if orient is None:
        return None
    facing = tuple(float(c) for c in (viewpoint if viewpoint is not None else (0.0, 0.0, 0.0)))
    if len(facing) != 3 or not all(np.isfinite(facing)):
        raise ValueError(f"viewpoint must be 3 finite coordinates, got {viewpoint!r}")
    return facing


@dataclass
class TileRecord:
    """How a tile fared: points, seconds of its tasks so far, its noise sigma, and the error that stopped it."""

    points: int = 0
    seconds: float = 0.0
    error: str | None = None
    noise: float | None = None  # the estimated noise sigma of its points, in the files' units
    k: int | None = None  # the survey's neighbourhood size (chosen, with k="auto")
    passes: int | None = None  # and its passes before the bias correction


def denoise_survey(survey: Survey, executor: Executor, write: Sequence[bool]) -> list[TileRecord]:
    """Run a seamless survey in waves of tasks, and write the tiles flagged in ``write``.

    A tile that cannot be read fails alone, and the survey goes on without it. A pass that fails
    stops the run: its neighbours' halos would miss its points, so no tile is written.

    Args:
        survey: the run; its work folder is created and, at the end, removed.
        executor: runs a wave: ``executor.map(function, argument tuples)`` -> [:data:`Outcome`].
        write: per tile, whether to write its output (False: its points serve only as halo).

    Returns:
        one :class:`TileRecord` per tile.
    """
    records = [TileRecord() for _ in survey.tiles]
    try:
        staged = executor.map(stage_tile, [(survey, t) for t in range(len(survey.tiles))])
        bounds: list[Bounds] = [None] * len(records)
        counts = [0] * len(records)
        for t, (result, error) in enumerate(staged):
            records[t].error = error
            if error is None:
                bounds[t], counts[t], seconds = result
                records[t].seconds += seconds
        frame = _survey_frame(bounds, counts)
        if survey.k == "auto":
            survey = _chosen(survey, frame, counts)
        for record in records:
            record.k, record.passes = survey.k, survey.options.iterations
        if frame.points >= 3 and not _run_waves(survey, executor, frame, bounds, records):
            return records
        todo = [t for t in range(len(records)) if write[t] and records[t].error is None]
        for t, (result, error) in zip(todo, executor.map(write_tile, [(survey, frame, t) for t in todo]), strict=True):
            records[t].error = None if error is None else f"cannot write: {error}"
            if error is None:
                records[t].points, seconds = result
                records[t].seconds += seconds
    finally:
        shutil.rmtree(survey.work, ignore_errors=True)
    return records


def _chosen(survey: Survey, frame: Frame, counts: Sequence[int]) -> Survey:
    """The survey with the size and pass count :func:`survey_settings` gives it (k="auto")."""
    given = {name: getattr(survey.options, name) for name in OPTION_NAMES}
    noise = given["noise"]
    if noise is not None:  # in the files' units; the trials see the frame's
        noise = tuple(n / frame.radius for n in noise) if isinstance(noise, tuple) else noise / frame.radius
    plan = DenoisePlan.validated(**{**given, "noise": noise})
    size, passes = survey_settings(survey, frame, counts, plan)
    return replace(survey, k=size, options=plan.fixed_at(size, passes).options)


def survey_settings(survey: Survey, frame: Frame, counts: Sequence[int], plan: DenoisePlan) -> tuple[int, int]:
    """The size and pass count k="auto" (``plan``) gives the merged survey: its tiles in order, in the frame.

    The trials run on the crop :func:`rpca_torch.selection.crop` takes of the merged cloud: every point
    of a survey of up to CROP_PATCHES x CROP_PATCH_POINTS points; else the CROP_PATCH_POINTS nearest
    of each of its seed points, found tile by tile (each tile's nearest to each seed, then the nearest
    of those), so no more than one tile is in memory. Ties between equal distances go to the earlier
    point, as the merged cloud's k-d tree may not order them.
    """
    total = int(sum(counts))
    if total < 3:
        return plan.candidates[0], 1 if plan.iterations == "auto" else plan.iterations
    starts = np.concatenate([[0], np.cumsum(counts)])
    if total <= CROP_PATCHES * CROP_PATCH_POINTS:
        merged = np.concatenate([_original(survey, frame, t) for t in range(len(counts)) if counts[t]])
        crop = torch.from_numpy(merged)[None]
        counted = torch.ones(1, total, dtype=torch.bool)
    else:
        seeds = torch.randperm(total, generator=torch.Generator().manual_seed(RECORRUPTION_SEED))[:CROP_PATCHES]
        ids, points = _seed_patches(survey, frame, counts, starts, seeds.numpy())
        index, inverse = np.unique(ids.reshape(-1), return_inverse=True)
        crop_points = np.empty((len(index), 3), dtype=points.dtype)
        crop_points[inverse] = points.reshape(-1, 3)
        core = np.zeros(len(index), dtype=bool)
        core[inverse.reshape(ids.shape)[:, : CROP_PATCH_POINTS // CROP_CORE_SHARE].reshape(-1)] = True
        crop, counted = torch.from_numpy(crop_points)[None], torch.from_numpy(core)[None]
    lengths = torch.tensor([crop.shape[1]])
    sizes, passes = settings_on_crops(crop, lengths, counted, lengths == total, plan)
    return int(sizes[0]), int(passes[0])


def _original(survey: Survey, frame: Frame, tile: int) -> np.ndarray:
    """A staged tile's points (N, 3) in the frame and compute dtype, in the file's own order."""
    staged = _in_frame(survey, frame, 0, np.load(_wave_path(survey, 0, tile)))
    points = np.empty_like(staged)
    points[np.load(survey.work / "order" / f"{tile}.npy")] = staged
    return points


def _seed_patches(survey: Survey, frame: Frame, counts, starts, seeds: np.ndarray):
    """The CROP_PATCH_POINTS nearest of the merged survey to each seed: ids (S, P) and points (S, P, 3).

    seeds: (S,) merged ids. Nearest first, a tie to the smaller id; each tile is read once, for every seed.
    """
    where = np.searchsorted(starts, seeds, side="right") - 1  # each seed's tile
    centres = np.empty((len(seeds), 3))
    for t in np.unique(where):
        centres[where == t] = _original(survey, frame, int(t))[seeds[where == t] - starts[t]]
    best = [(np.empty(0), np.empty(0, dtype=np.int64), np.empty((0, 3))) for _ in seeds]
    for t in range(len(counts)):
        if not counts[t]:
            continue
        points = _original(survey, frame, t)
        wide = points.astype(np.float64)
        for s, centre in enumerate(centres):
            squared = ((wide - centre) ** 2).sum(1)
            keep = (
                np.argpartition(squared, CROP_PATCH_POINTS)[:CROP_PATCH_POINTS]
                if len(points) > CROP_PATCH_POINTS
                else slice(None)
            )
            distance, ids, kept = best[s]
            distance = np.concatenate([distance, squared[keep]])
            ids = np.concatenate([ids, starts[t] + np.arange(len(points))[keep]])
            kept = np.concatenate([kept, points[keep]])
            order = np.lexsort((ids, distance))[:CROP_PATCH_POINTS]
            best[s] = (distance[order], ids[order], kept[order])
    return np.stack([ids for _, ids, _ in best]), np.stack([kept for _, _, kept in best])


def _survey_frame(bounds: Sequence[Bounds], counts: Sequence[int]) -> Frame:
    present = [b for b in bounds if b is not None]
    if not present:
        return Frame(np.zeros(3), 1.0, 0)
    centre, radius = unit_frame(np.min([b[0] for b in present], 0), np.max([b[1] for b in present], 0))
    return Frame(centre, radius, int(sum(counts)))


def _run_waves(
    survey: Survey, executor: Executor, frame: Frame, bounds: list[Bounds], records: list[TileRecord]
) -> bool:
    """The passes, wave by wave, over the tiles that have points; False when one failed (it fails every tile)."""
    busy = [t for t, b in enumerate(bounds) if b is not None]
    halos: list[float | None] = [None] * len(bounds)  # each pass starts from twice the last one's reach
    for wave in range(1, survey.waves + 1):
        outcomes = executor.map(filter_tile, [(survey, frame, tuple(bounds), wave, t, halos[t]) for t in busy])
        failed = next(((t, e) for t, (_, e) in zip(busy, outcomes, strict=True) if e is not None), None)
        if failed is not None:
            why = f"the seamless run stopped: tile {survey.tiles[failed[0]][0]} failed in pass {wave}: {failed[1]}"
            for record in records:
                record.error = record.error or why
            return False
        for t, (result, _) in zip(busy, outcomes, strict=True):
            bounds[t], farthest, noise, seconds = result
            halos[t] = 2.0 * farthest
            records[t].noise = records[t].noise if noise is None else noise
            records[t].seconds += seconds
    return True


def _outcome(function: Callable, arguments: tuple) -> Outcome:
    try:
        return function(*arguments), None
    except Exception as error:  # the task's failure is its tile's record, not the run's end
        return None, f"{type(error).__name__}: {error}"


class LocalExecutor:
    """Runs a wave's tasks here, one after the other; ``done`` is called after each."""

    def __init__(self, done: Callable[[], None] = lambda: None) -> None:
        self.done = done

    def map(self, function: Callable, arguments: Sequence[tuple]) -> list[Outcome]:
        """Each task's :data:`Outcome`, in order."""
        outcomes = []
        for args in arguments:
            outcomes.append(_outcome(function, args))
            self.done()
        return outcomes


class TorchrunExecutor:
    """Runs a wave over the processes of a torchrun: each takes every world-th task; all get every outcome."""

    def __init__(self, group: Any, rank: int, world: int, done: Callable[[], None] = lambda: None) -> None:
        self.group, self.rank, self.world, self.done = group, rank, world, done

    def map(self, function: Callable, arguments: Sequence[tuple]) -> list[Outcome]:
        """Each task's :data:`Outcome`, in order, on every process."""
        import torch.distributed as dist

        mine = {}
        for i in range(self.rank, len(arguments), self.world):
            mine[i] = _outcome(function, arguments[i])
            self.done()
        everyone: list[dict] = [{} for _ in range(self.world)]
        dist.all_gather_object(everyone, mine, group=self.group)
        merged = {i: outcome for part in everyone for i, outcome in part.items()}
        return [merged[i] for i in range(len(arguments))]


class DaskExecutor:
    """Runs a wave on a Dask cluster, one task per tile.

    Args:
        client: a ``distributed.Client``. A task whose worker dies is run again elsewhere by the
            scheduler (up to its ``distributed.scheduler.allowed-failures``, then it fails with
            KilledWorker); each outcome is released as soon as it arrives, so a worker that dies
            later costs no finished task.
        done: called after each task.
    """

    def __init__(self, client: Any, done: Callable[[], None] = lambda: None) -> None:
        self.client, self.done = client, done

    def map(self, function: Callable, arguments: Sequence[tuple]) -> list[Outcome]:
        """Each task's :data:`Outcome`, in order."""
        from distributed import as_completed

        run = uuid.uuid4().hex[:8]
        futures = [
            self.client.submit(_outcome, function, args, key=f"rpca-{function.__name__}-{i}-{run}")
            for i, args in enumerate(arguments)
        ]
        where = {future.key: i for i, future in enumerate(futures)}
        outcomes: list[Outcome] = [(None, "not run")] * len(futures)
        for future in as_completed(futures):
            i = where[future.key]
            try:
                outcomes[i] = future.result()
            except Exception as error:  # the task itself could not run (KilledWorker, lost scheduler)
                outcomes[i] = None, f"{type(error).__name__}: {error}"
            futures[i] = None
            future.release()
            self.done()
        return outcomes
