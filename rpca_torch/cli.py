"""``rpca-denoise``: denoise point-cloud files from the command line, on one machine or many.

Exit status: 0 every file was written or skipped; 1 at least one file failed (see the summary or
--report), or the report could not be written; 2 a bad command line, no input files found, two
inputs that would write one output, a report path that is an input or an output, an output
folder that is an input's own folder without --overwrite, or a broken distributed environment;
128 + the signal's number when SIGINT or SIGTERM stopped the run (the report then holds the files
finished before it).
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ._types import KNN_BACKENDS, WEIGHTINGS
from .data.io import (
    FORMATS,
    CloudFileError,
    create_temporary,
    read_cloud,
    remove_stale_temporaries,
    replaced_atomically,
    write_cloud,
)
from .functional import rpca_denoise
from .module import LEARNED_PRESET, PRESETS
from .net import RPCANet
from .normals import ORIENTATIONS, orient_normals
from .options import CloudDecision, DenoiseOptions, DenoisePlan, RPCAResult
from .survey import unit_frame
from .tiling import refuse_untileable, rpca_denoise_tiled

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
# The options a --preset sets; the command line's own flags for them override it.
PRESET_OPTIONS = ("k", "iterations", "sharpness_angle")
# --preset learned is RPCANet with its trained weights: of the filter's options only --k applies.
LEARNED_OPTIONS = {"k": "auto", "iterations": None, "sharpness_angle": None}


@dataclass(frozen=True)
class Job:
    """One input file and the output it is written to."""

    source: Path
    target: Path


class UsageError(Exception):
    """A problem with the command line or its environment, found before any file is processed: exit 2."""


class Stopped(KeyboardInterrupt):
    """SIGTERM, raised in the main process like Ctrl-C's KeyboardInterrupt."""

    signum = signal.SIGTERM


def build_parser() -> argparse.ArgumentParser:
    """The command line's arguments, in three groups: the filter, the outputs, the run."""
    parser = argparse.ArgumentParser(
        prog="rpca-denoise",
        description="Denoise point clouds with the robust-PCA filter of Leal Narvaez & Leal Narvaez (GRAPP 2006). "
        "Each output keeps its input's relative path and name; every attribute besides the coordinates "
        "(colours, intensity, classification, ...) is carried through unchanged, also by --format where the "
        "new format can hold it (a file it cannot hold fails with the reason).",
        epilog="Exit status: 0 all files written or skipped, 1 some files failed, 2 bad command line or refused plan, "
        "128+N stopped by signal N. Under torchrun (RANK/WORLD_SIZE set) each process takes a disjoint share of the "
        "files.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="files, folders or glob patterns (" + ", ".join(sorted(FORMATS)) + ")",
    )
    parser.add_argument(
        "-o", "--output-dir", required=True, type=Path, default=argparse.SUPPRESS, help="folder for the denoised files"
    )
    parser.add_argument("-r", "--recursive", action="store_true", help="search folders recursively")
    _filter_arguments(parser.add_argument_group("the filter (defaults: rpca_torch.DenoiseOptions, the paper's method)"))
    _output_arguments(parser.add_argument_group("outputs"))
    _run_arguments(parser.add_argument_group("the run"))
    _survey_arguments(parser.add_argument_group("tiled surveys and clusters"))
    return parser


def _filter_arguments(group) -> None:
    """The preset and the options of the filter; defaults from :class:`DenoiseOptions`."""
    defaults = DenoiseOptions()
    group.add_argument(
        "--preset",
        choices=sorted([*PRESETS, LEARNED_PRESET]),
        default="paper",
        help="paper: the paper's method; auto: k and passes chosen from each cloud; sharp: the same k rule, two passes "
        "of the edge-keeping variant (--k, --iterations and --sharpness-angle override them); learned: RPCANet, "
        "the small network shipped with its weights, its k chosen per cloud (--k overrides it, --noise applies; "
        "the filter's other options do not)",
    )
    group.add_argument(
        "--k",
        type=_size,
        default=argparse.SUPPRESS,
        help="neighbourhood size, or auto: chosen per cloud from its residuals "
        "(default: the preset's, 16 for paper; a cloud of fewer points uses all of them)",
    )
    group.add_argument(
        "--iterations",
        type=_size,
        default=argparse.SUPPRESS,
        help="passes before the bias correction, or auto (default: the preset's, 1 for paper)",
    )
    group.add_argument(
        "--sharpness-angle",
        type=float,
        default=argparse.SUPPRESS,
        metavar="DEGREES",
        help="keep edges whose faces meet at more than about this angle, in (0, 90) (default: the preset's, "
        "20 for sharp, none otherwise)",
    )
    group.add_argument(
        "--spread",
        type=int,
        default=defaults.spread,
        metavar="ROUNDS",
        help="rounds of tangential repulsion after the filter, which even out the output's spacing "
        f"(default {defaults.spread}: none, the paper; docs/beyond_the_paper.md)",
    )
    group.add_argument(
        "--noise",
        type=float,
        default=None,
        metavar="SIGMA",
        help="the noise's standard deviation in the files' units, where known (a scanner's range noise): --k auto "
        "(and --preset learned's size choice) chooses with it instead of estimating it from each file (which takes "
        "thin walls for noise)",
    )
    group.add_argument(
        "--weighting",
        choices=WEIGHTINGS,
        default=defaults.weighting,
        help="robust 1/d weights or uniform (classic PCA)",
    )
    group.add_argument("--no-shift", action="store_true", help="turn off the feature-preserving shift")
    group.add_argument("--no-shrink", action="store_true", help="turn off the shrinkage prevention")
    group.add_argument(
        "--no-bias-correction", action="store_true", help="one pass instead of the bootstrap correction 2F(P) - F(F(P))"
    )
    group.add_argument("--knn-backend", choices=KNN_BACKENDS, default=defaults.knn_backend, help="neighbour search")


def _output_arguments(group) -> None:
    """What is written, and where."""
    group.add_argument(
        "--normals",
        action="store_true",
        help="also write the estimated normals: into fields named nx ny nz, else as three new ones",
    )
    group.add_argument(
        "--orient",
        choices=ORIENTATIONS,
        help="turn the written normals (with --normals; their signs are arbitrary otherwise): viewpoint (towards "
        "--viewpoint: a scanner's position; the one --seamless takes), disambiguate (towards most neighbours), mst "
        "or spectral (consistent over each cloud, outward on a closed surface; spectral leaves fewer inward), "
        "visibility (outward on a closed object, from where each point is seen; best across thin parts); "
        "rpca_torch.orient_normals",
    )
    group.add_argument(
        "--viewpoint",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="the point --orient viewpoint turns the normals towards, in the files' units (default: the origin)",
    )
    group.add_argument(
        "--format", choices=sorted({s.lstrip(".") for s in FORMATS}), help="output format (default: the input's)"
    )
    existing = group.add_mutually_exclusive_group()
    existing.add_argument(
        "--skip-existing", action="store_true", help="leave outputs that already exist (resume an interrupted run)"
    )
    existing.add_argument(
        "--overwrite",
        action="store_true",
        help="replace existing outputs; also allows writing into an input's own folder (never over an input)",
    )
    group.add_argument(
        "--report",
        type=Path,
        help="write a JSON line per file (path, output, status, points, seconds, error, and what the "
        "filter did: k, passes, noise, bias_correction) as files finish, and print a line per file at the end",
    )
    group.add_argument(
        "--preview",
        type=Path,
        metavar="DIR",
        help="also write a before/after PNG per file into DIR (named after the output, plus .png; needs matplotlib)",
    )


def _run_arguments(group) -> None:
    """Where and how the filter runs."""
    group.add_argument(
        "--device",
        default="cpu",
        type=_device,
        help="cpu, cuda, cuda:N or mps (under torchrun, cuda means cuda:LOCAL_RANK)",
    )
    group.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default="float32",
        help="compute precision (each file is moved to its own unit frame in float64 first, "
        "so float32 keeps the file's precision at any scale)",
    )
    group.add_argument(
        "--max-tile-points",
        type=int,
        default=None,
        help="denoise a file of more points than this tile by tile, with the memory of one tile and its halo "
        "(rpca_torch.rpca_denoise_tiled: the same output; --k auto is chosen once for the whole file); "
        "not with --sharpness-angle, --spread, --preset learned or --iterations auto with an integer --k",
    )
    group.add_argument(
        "--batch-size",
        type=int,
        default=1,
        help="clouds denoised together as one padded batch (a failing batch is retried cloud by cloud)",
    )
    group.add_argument(
        "--workers",
        type=int,
        default=0,
        help="processes reading files ahead of the filter (0: read in the main process)",
    )
    group.add_argument(
        "--rendezvous-timeout",
        type=float,
        default=120.0,
        help="seconds to wait for the other processes of a distributed run",
    )
    group.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bar and no summary line; failures are still listed"
    )


def _survey_arguments(group) -> None:
    """Seamless tiles and the Dask cluster."""
    group.add_argument(
        "--seamless",
        action="store_true",
        help="the inputs are tiles of one survey: denoise them as one cloud, each tile with a halo of its "
        "neighbours' points, so no border leaves a seam; each output holds its own tile's points (needs an integer "
        "--k and --iterations, no --sharpness-angle)",
    )
    group.add_argument(
        "--scheduler",
        metavar="HOST:PORT",
        help="run one task per file (per tile and pass with --seamless) on this Dask scheduler; every worker must "
        "see the inputs, the output folder and the work folder at the same paths (needs rpca-torch[dask])",
    )
    group.add_argument(
        "--work-dir",
        type=Path,
        help="--seamless: where to make the folder .rpca-seamless for the passes' intermediate points (about 12-24 "
        "bytes per point and pass; removed at the end) (default: the output folder)",
    )


def _size(text: str) -> int | str:
    """An integer or "auto" (--k, --iterations)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither an integer nor auto") from None


def _device(text: str) -> torch.device:
    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a device: use cpu, cuda, cuda:N or mps") from None
    if device.type not in ("cpu", "cuda", "mps"):
        raise argparse.ArgumentTypeError(f"{text!r}: use cpu, cuda, cuda:N or mps")
    return device


@dataclass
class Run:
    """A checked plan: this process's place in the run, its jobs, and where records go."""

    jobs: list[Job]
    unusable: list[tuple[str, str]]  # inputs that name no usable file, with the reason
    rank: int
    world: int
    device: torch.device
    report: Report | None
    group: Any  # the process group of a distributed run, else None
    client: Any = None  # the distributed.Client of --scheduler, else None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line on ``argv`` (None: sys.argv); the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.preset == LEARNED_PRESET:
        _check_learned(parser, args)
    preset = LEARNED_OPTIONS if args.preset == LEARNED_PRESET else PRESETS[args.preset]
    preset = {name: getattr(DenoiseOptions(), name) for name in PRESET_OPTIONS} | preset
    for name in PRESET_OPTIONS:
        setattr(args, name, getattr(args, name, preset[name]))
    if args.k != "auto" and args.k < 3 or args.iterations not in ("auto", None) and args.iterations < 1:
        parser.error("--k must be >= 3 or auto and --iterations >= 1 or auto")
    if args.sharpness_angle is not None and not 0 < args.sharpness_angle < 90:
        parser.error(f"--sharpness-angle must be in (0, 90) degrees, got {args.sharpness_angle}")
    if args.noise is not None and not (args.k == "auto" and math.isfinite(args.noise) and args.noise > 0):
        parser.error(
            f"--noise needs --k auto (or --preset auto, sharp or learned) and a number > 0; got {args.noise}, "
            f"--k {args.k}"
        )
    if args.spread < 0:
        parser.error(f"--spread must be >= 0 rounds, got {args.spread}")
    if args.batch_size < 1 or args.workers < 0:
        parser.error("--batch-size must be >= 1 and --workers >= 0")
    if args.orient is not None and not args.normals or args.viewpoint is not None and args.orient != "viewpoint":
        parser.error("--orient turns the written normals: it needs --normals; --viewpoint needs --orient viewpoint")
    if args.viewpoint is not None and not all(map(math.isfinite, args.viewpoint)):
        parser.error(f"--viewpoint takes finite coordinates, got {' '.join(map(str, args.viewpoint))}")
    if args.seamless:
        _check_seamless(parser, args)
    if args.max_tile_points is not None:
        _check_tiled(parser, args)
    try:
        run = plan(args)
    except UsageError as error:
        print(f"rpca-denoise: {error}", file=sys.stderr)
        return EXIT_USAGE
    return execute(run, args)


def _check_learned(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse, naming them, the filter's options that --preset learned (RPCANet) does not have."""
    defaults = DenoiseOptions()
    given = [f"--{name.replace('_', '-')}" for name in ("iterations", "sharpness_angle") if hasattr(args, name)]
    given += [
        flag
        for flag, differs in (
            ("--weighting", args.weighting != defaults.weighting),
            ("--no-shift", args.no_shift),
            ("--no-shrink", args.no_shrink),
            ("--no-bias-correction", args.no_bias_correction),
            ("--knn-backend", args.knn_backend != defaults.knn_backend),
            ("--spread", args.spread != defaults.spread),
            ("--seamless", args.seamless),
        )
        if differs
    ]
    if given:
        parser.error(
            f"--preset learned runs RPCANet with its trained weights and passes; of the filter's options only --k "
            f"and --noise apply, not {', '.join(given)}"
        )


def _check_seamless(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse, with the reason, what a seamless survey cannot run exactly."""
    if args.iterations == "auto" and args.k != "auto" or args.sharpness_angle is not None:
        parser.error(
            "--seamless needs --k auto or an integer --iterations, and no --sharpness-angle: the noise-ratio rule's "
            "passes (or the sharp variant's wider rings) would differ across a border; --k auto (--preset auto) is "
            "chosen once, for the merged survey"
        )
    if args.spread:
        parser.error("--seamless cannot take --spread: its rounds reach beyond a tile's halo")
    if args.knn_backend not in ("auto", "kdtree", "pykdtree"):
        parser.error(f"--seamless searches its halos with a k-d tree; --knn-backend {args.knn_backend} does not apply")
    if args.batch_size != 1 or args.workers or args.preview is not None:
        parser.error("--seamless runs tile by tile in tasks of its own: --batch-size, --workers, --preview don't apply")
    if args.orient not in (None, "viewpoint"):
        parser.error(
            f"--seamless takes only --orient viewpoint, which turns each normal on its own: --orient {args.orient} "
            "follows each point's neighbours, which a tile's border cuts off; orient the merged points' normals with "
            "rpca_torch.orient_normals"
        )


def _check_tiled(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse, with the reason, a --max-tile-points run that a tile cannot give exactly."""
    if args.max_tile_points < 1:
        parser.error(f"--max-tile-points must be >= 1, got {args.max_tile_points}")
    if args.preset == LEARNED_PRESET or args.seamless:
        parser.error("--max-tile-points tiles the filter of one file: not --preset learned, nor --seamless (a survey)")
    plan = DenoisePlan.validated(k=args.k, **_switches(args))
    try:
        refuse_untileable(plan.options, "--max-tile-points", plan.k_mode)
    except ValueError as error:
        parser.error(str(error))


def plan(args: argparse.Namespace) -> Run:
    """Everything checked before any file is touched; a refusal is a :class:`UsageError`."""
    jobs, unusable = collect_jobs(args.inputs, args.output_dir, args.recursive, args.format)
    check_plan(jobs, args)
    rank, world, local_rank = distributed_environment()
    report = Report(args.report) if args.report and rank == 0 else None  # before meeting: a refusal ends every rank
    try:
        group = _rendezvous(args.rendezvous_timeout, world) if world > 1 else None
        client = _dask_client(args.scheduler, args.rendezvous_timeout, world) if args.scheduler else None
    except UsageError:
        if report is not None:
            report.discard()
        raise
    device = torch.device(f"cuda:{local_rank}") if args.device == torch.device("cuda") and world > 1 else args.device
    return Run(jobs, unusable, rank, world, device, report, group, client)


def _dask_client(address: str, timeout: float, world: int):
    """A client of the Dask scheduler at address (HOST:PORT), or a :class:`UsageError` saying why not."""
    if world > 1:
        raise UsageError("--scheduler sends the tasks to a Dask cluster: start one process, not a torchrun")
    try:
        from distributed import Client
    except ImportError:
        raise UsageError("--scheduler needs Dask's distributed: pip install 'rpca-torch[dask]'") from None
    try:
        return Client(address, timeout=f"{timeout}s")
    except Exception as error:
        raise UsageError(
            f"could not reach the Dask scheduler at {address} within {timeout:g} s ({type(error).__name__}: {error})"
        ) from None


def execute(run: Run, args: argparse.Namespace) -> int:
    """Process this process's share, stopping cleanly on SIGINT or SIGTERM; the exit status."""
    records: list[dict] = []

    def add(record: dict) -> None:
        records.append(record)
        if run.report is not None:
            run.report.add(record)

    signal.signal(signal.SIGTERM, _raise_stopped)
    start, stopped = time.perf_counter(), None
    try:
        if run.rank == 0:
            for pattern, why in run.unusable:
                add({"path": pattern, "output": None, "status": "failed", "points": 0, "seconds": 0.0, "error": why})
        if args.seamless:
            run_survey(run, args, add)
        else:
            run_jobs(run.jobs[run.rank :: run.world], args, run.device, add, (run.rank, run.world), run.client)
    except KeyboardInterrupt as interrupt:  # Ctrl-C or SIGTERM: keep what is done
        stopped = getattr(interrupt, "signum", signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if run.client is not None:
            run.client.close()
    records = _gather_records(records, run.group)
    code = EXIT_FAILED if any(r["status"] == "failed" for r in records) else EXIT_OK
    if run.rank == 0:
        if run.report is not None and not run.report.finish(records):
            code = EXIT_FAILED
        _summary(
            records,
            time.perf_counter() - start,
            run.world,
            args.quiet,
            stopped,
            len(run.jobs) + len(run.unusable),
            bool(args.report),
        )
    return 128 + int(stopped) if stopped else code


def collect_jobs(
    inputs: Sequence[str], output_dir: Path, recursive: bool, fmt: str | None
) -> tuple[list[Job], list[tuple[str, str]]]:
    """The jobs of the inputs, and the inputs that name no usable file.

    The jobs, sorted by input path: each input file with its target, the output folder plus the
    file's path relative to the folder it was found in (a file or glob match: its own folder;
    symbolic links are not followed out of it). A folder's scan skips the output folder. A file
    reached twice is one job, named after the real file where a link and its target are both
    found. Also the inputs that name no usable file, with the reason: (input, reason).
    """
    found: dict[Path, tuple[bool, str, Job]] = {}
    unusable = []
    outputs = (output_dir.resolve(), Path(os.path.abspath(output_dir)))
    for pattern in inputs:
        path = Path(pattern)
        if path.is_dir():  # never the outputs of an earlier run into a folder inside this one
            candidates = [
                (m, m.relative_to(path))
                for m in (path.rglob("*") if recursive else path.glob("*"))
                if m.is_file() and _is_cloud_name(m) and not _inside(m, outputs)
            ]
        elif path.exists():
            candidates = [(path, Path(path.name))] if _is_cloud_name(path) else []
            if not candidates:
                unusable.append((pattern, _why_not_a_cloud(path)))
        else:
            candidates = [
                (Path(m), Path(Path(m).name))
                for m in glob.glob(pattern, recursive=recursive)
                if Path(m).is_file() and _is_cloud_name(Path(m))
            ]
            if not candidates:
                unusable.append(
                    (pattern, "no matching point-cloud file" if glob.has_magic(pattern) else "no such file")
                )
        for file, relative in candidates:
            target = output_dir / relative
            if fmt:
                target = target.with_suffix("." + fmt)
            key = (file.is_symlink(), str(file))  # the real file first, then by name
            real = file.resolve()
            if real not in found or key < found[real][:2]:
                found[real] = (*key, Job(file, target))
    return sorted((entry[2] for entry in found.values()), key=lambda j: str(j.source)), unusable


def _inside(path: Path, folders: tuple[Path, Path]) -> bool:
    """Whether path lies in the folder given as (resolved, absolute) paths, by either spelling."""
    return folders[0] in path.resolve().parents or folders[1] in Path(os.path.abspath(path)).parents


def _is_cloud_name(path: Path) -> bool:
    return path.suffix.lower() in FORMATS and not path.name.startswith(".")


def _why_not_a_cloud(path: Path) -> str:
    if path.name.startswith("."):
        return "a hidden file (names starting with '.' are skipped)"
    return f"unsupported extension {path.suffix!r} (supported: {', '.join(sorted(FORMATS))})"


def check_plan(jobs: list[Job], args: argparse.Namespace) -> None:
    """Raise :class:`UsageError` for a plan that could lose data, before any file is touched."""
    if not jobs:
        raise UsageError("no point-cloud files found in " + " ".join(args.inputs))
    output = args.output_dir.resolve()
    if output in {j.source.resolve().parent for j in jobs} and not args.overwrite:
        raise UsageError(
            f"refusing to write into {args.output_dir}, the folder of an input; pass --overwrite to allow it"
        )
    by_target: dict[Path, list[Job]] = {}
    for job in jobs:
        by_target.setdefault(job.target.resolve(), []).append(job)
    for same in by_target.values():
        if len(same) > 1:
            raise UsageError(
                f"{' and '.join(str(j.source) for j in same)} would be written to the same output {same[0].target}; "
                "run them into separate output folders, or rename one"
            )
    if args.report:
        report = args.report.resolve()
        clash = next((j for j in jobs if report in (j.source.resolve(), j.target.resolve())), None)
        if clash is not None:
            role = "input" if report == clash.source.resolve() else "output"
            raise UsageError(
                f"--report {args.report} is the {role} {clash.source if role == 'input' else clash.target}; choose "
                "another path"
            )
        if report.is_dir():
            raise UsageError(f"--report {args.report} is a folder; give a file path")
    if args.preview is not None:
        if args.preview.exists() and not args.preview.is_dir():
            raise UsageError(f"--preview {args.preview} is a file; give a folder")
        if importlib.util.find_spec("matplotlib") is None:
            raise UsageError("--preview needs matplotlib: pip install 'rpca-torch[viz]'")


def distributed_environment() -> tuple[int, int, int]:
    """This process's place in a distributed run, from torchrun's variables.

    (rank, world size, local rank) from torchrun's variables, checked: a stale or partial set
    (no launcher, MASTER_ADDR missing, a rank outside the world) is a :class:`UsageError`.
    """
    names = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
    raw = {n: os.environ.get(n) for n in names}
    if raw["RANK"] is None and raw["WORLD_SIZE"] is None:
        return 0, 1, 0
    try:
        rank, world, local_rank = (
            int(raw[n] if raw[n] is not None else default) for n, default in zip(names, ("0", "1", "0"), strict=True)
        )
    except ValueError:
        raise UsageError(
            "RANK, WORLD_SIZE and LOCAL_RANK must be integers, got " + ", ".join(f"{n}={raw[n]!r}" for n in names)
        ) from None
    if world < 1 or not 0 <= rank < world:
        raise UsageError(
            f"RANK={rank} and WORLD_SIZE={world} do not describe a process of the run (0 <= RANK < WORLD_SIZE)"
        )
    if world > 1 and not (os.environ.get("MASTER_ADDR") and os.environ.get("MASTER_PORT")):
        raise UsageError(
            f"WORLD_SIZE={world} but MASTER_ADDR or MASTER_PORT is not set: stale variables from another run? "
            "Unset RANK and WORLD_SIZE, or start the command under torchrun"
        )
    return rank, world, local_rank


def _rendezvous(timeout: float, world: int):
    """Meet the other processes of a distributed run.

    Join the other processes within ``timeout`` seconds; return a process group for the final
    gather of the records, whose timeout allows the processes to finish hours apart.
    """
    import torch.distributed as dist

    try:
        dist.init_process_group("gloo", timeout=timedelta(seconds=timeout))
    except Exception as error:
        raise UsageError(
            f"could not reach the other {world - 1} process(es) at "
            f"{os.environ['MASTER_ADDR']}:{os.environ['MASTER_PORT']} "
            f"within {timeout:g} s ({type(error).__name__}); stale RANK/WORLD_SIZE in the environment? "
            "Unset them, or start the command under torchrun"
        ) from None
    return dist.new_group(backend="gloo", timeout=timedelta(days=7))


def _raise_stopped(signum, frame) -> None:
    raise Stopped()


class Report:
    """The --report file, written as files finish.

    The --report file: a JSON line per file as it finishes, flushed, in a temporary beside the
    path; :meth:`finish` writes every record in file order and renames it into place.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_temporaries([path])
            self.temporary = create_temporary(path)
            self.file = open(self.temporary, "wb", buffering=0)  # nothing left to flush at close
        except OSError as error:
            raise UsageError(f"cannot write the report {path}: {error.strerror or error}") from None
        self.error: str | None = None

    def add(self, record: dict) -> None:
        """Write one file's record as a line, flushed; a write error is kept for :meth:`finish`."""
        if self.error is None:
            try:
                _write_all(self.file, (json.dumps(record) + "\n").encode())
            except OSError as error:
                self.error = error.strerror or str(error)

    def discard(self) -> None:
        """Close and remove the temporary, leaving no report (a refused run, or a failed write)."""
        self.file.close()
        self.temporary.unlink(missing_ok=True)

    def finish(self, records: list[dict]) -> bool:
        """Write all records and put the report in place; False, with a message, if that fails."""
        try:
            self.file.seek(0)
            self.file.truncate()
            _write_all(self.file, "".join(json.dumps(r) + "\n" for r in records).encode())
            self.file.close()
            os.replace(self.temporary, self.path)
            return True
        except OSError as error:
            self.discard()
            print(f"rpca-denoise: cannot write the report {self.path}: {error.strerror or error}", file=sys.stderr)
            return False


def _write_all(file, data: bytes) -> None:
    """Write all of data to an unbuffered file (a raw write may take only part of it)."""
    view = memoryview(data)
    while view:
        view = view[file.write(view) :]


def run_jobs(
    share: list[Job], args: argparse.Namespace, device: torch.device, add, where: tuple[int, int], client=None
) -> None:
    """Process this process's share of the jobs.

    Process this process's jobs (``where``: its rank and the world size), passing a record for
    each to ``add`` as it finishes; with a Dask ``client``, one task per file on its cluster.
    """
    todo = []
    for job, record in _existing_outputs(share, args):
        if record is None:
            todo.append(job)
        else:
            add(record)
    settings = (
        args.k,
        device,
        getattr(torch, args.dtype),
        _switches(args),
        _normals_wanted(args),
        args.max_tile_points,
    )
    progress = None if args.quiet else _progress(len(todo), *where)
    if client is not None:
        from .survey import DaskExecutor

        tasks = [(job, settings, args.preview, args.output_dir) for job in todo]
        for job, (records, error) in zip(todo, DaskExecutor(client).map(process_file, tasks), strict=True):
            for record in records or [_record(job, "failed", error=f"the task failed: {error}")]:
                add(record)
            if progress is not None:
                progress.update()
    else:
        preview = _preview_paths(args.preview, args.output_dir)
        for batch in read_batches(todo, args.batch_size, args.workers, add):
            for record in _process_batch(batch, settings, preview):
                add(record)
            if progress is not None:
                progress.update(len(batch))
    if progress is not None:
        progress.close()


def _existing_outputs(jobs: list[Job], args: argparse.Namespace):
    """Each job with the record that settles it before any work (an output in the way), else None.

    Removes the temporaries that killed runs left beside the outputs first.
    """
    inputs = {j.source.resolve() for j in jobs}
    remove_stale_temporaries([job.target for job in jobs])
    for job in jobs:
        if job.target.resolve() in inputs:
            yield job, _record(job, "failed", error="the output would replace an input file")
        elif job.target.exists() and args.skip_existing:
            yield job, _record(job, "skipped")
        elif job.target.exists() and not args.overwrite:
            yield job, _record(job, "failed", error="the output exists; pass --skip-existing or --overwrite")
        else:
            yield job, None


def _switches(args: argparse.Namespace) -> dict:
    """The filter's options from the command line (besides k); for --preset learned, that and the noise."""
    if args.preset == LEARNED_PRESET:
        return {"preset": LEARNED_PRESET, "noise": args.noise}
    return dict(
        weighting=args.weighting,
        shift=not args.no_shift,
        shrink=not args.no_shrink,
        bias_correction=not args.no_bias_correction,
        knn_backend=args.knn_backend,
        iterations=args.iterations,
        sharpness_angle=args.sharpness_angle,
        noise=args.noise,
        spread=args.spread,
    )


def _normals_wanted(args: argparse.Namespace) -> tuple[str | None, tuple[float, float, float] | None] | None:
    """None without --normals, else the orientation to give them: (--orient or None, --viewpoint or None)."""
    return (args.orient, tuple(args.viewpoint) if args.viewpoint else None) if args.normals else None


def process_file(job: Job, settings, preview_dir: Path | None, output_dir: Path) -> list[dict]:
    """A Dask task: read, denoise and write one file (and its preview); its records."""
    cloud, error = read_job(job)
    if error is not None:
        return [_record(job, "failed", error=error)]
    return _process_batch([(job, cloud)], settings, _preview_paths(preview_dir, output_dir))


def run_survey(run: Run, args: argparse.Namespace, add) -> None:
    """Denoise the jobs as the tiles of one survey (--seamless), here, over torchrun or on Dask."""
    from .survey import DaskExecutor, LocalExecutor, TorchrunExecutor, denoise_tiles

    settled = list(_existing_outputs(run.jobs, args))
    passes = None if args.k == "auto" else args.iterations + (not args.no_bias_correction)  # "auto": not known yet
    total = len(run.jobs) * (passes + 2) if run.world == 1 and passes else None  # a rank runs an uneven share
    progress = None if args.quiet else _progress(total, run.rank, run.world, "task")
    done = progress.update if progress is not None else lambda: None
    if run.client is not None:
        executor = DaskExecutor(run.client, done)
    elif run.world > 1:
        executor = TorchrunExecutor(run.group, run.rank, run.world, done)
    else:
        executor = LocalExecutor(done)
    outcomes = denoise_tiles(
        [(j.source, j.target) for j in run.jobs],
        args.k,
        work_dir=args.work_dir or args.output_dir,
        dtype=args.dtype,
        device=str(run.device),
        normals=args.normals,
        orient=args.orient,
        viewpoint=args.viewpoint,
        executor=executor,
        write=[record is None for _, record in settled],
        **_switches(args),
    )
    if progress is not None:
        progress.close()
    for (job, record), outcome in zip(settled, outcomes, strict=True):
        if run.rank:
            continue
        if record is None:
            status = "done" if outcome.error is None else "failed"
            decision = {"k": outcome.k, "passes": outcome.passes, "bias_correction": not args.no_bias_correction}
            noise = {"noise": None if outcome.noise is None else float(f"{outcome.noise:.4g}")}
            record = {**_record(job, status, outcome.points, outcome.seconds, outcome.error), **decision, **noise}
        add(record)


def read_batches(todo: list[Job], batch_size: int, workers: int, add):
    """Yield batches of (job, cloud) in order, as files are read.

    Yield batches of (job, cloud), in order, as files are read (by ``workers`` processes ahead of
    the filter, or here). A file that cannot be read gets a failed record through ``add``.
    """
    batch = []
    for job, (cloud, error) in zip(todo, _read_all(todo, workers), strict=True):
        if error is not None:
            add(_record(job, "failed", error=error))
            continue
        batch.append((job, cloud))
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def _read_all(todo: list[Job], workers: int):
    """(cloud, error) for each job in order.

    With workers, up to 2 files per worker are read ahead. When a reading process dies (killed, out of memory) every
    read in flight is lost: each is retried alone, and the one that dies again fails ("the process reading this file
    died").
    """
    if not workers:
        yield from (read_job(job) for job in todo)
        return
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("fork")

    def start(count: int):
        return ProcessPoolExecutor(count, mp_context=context, initializer=_reader_signals)

    pool = start(workers)
    ahead = {}
    try:
        for i in range(len(todo)):
            try:
                for j in range(i, min(i + 2 * workers, len(todo))):
                    if j not in ahead:
                        ahead[j] = pool.submit(read_job, todo[j])
                result = ahead[i].result()
            except BrokenProcessPool:
                pool.shutdown(wait=False, cancel_futures=True)
                ahead = {j: _Done(_read_alone(todo[j], start)) for j in sorted({i, *ahead})}
                pool = start(workers)
                result = ahead[i].result()
            del ahead[i]
            yield result
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _read_alone(job: Job, start):
    """Read one file in a process of its own: (None, the reason) if that process dies too."""
    from concurrent.futures.process import BrokenProcessPool

    pool = start(1)
    try:
        return pool.submit(read_job, job).result()
    except BrokenProcessPool:
        return None, "the process reading this file died (killed, or out of memory?)"
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _reader_signals() -> None:
    """In a reading process: Ctrl-C is the main process's to handle; SIGTERM just ends it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class _Done:
    """A finished read, in place of a future."""

    def __init__(self, result) -> None:
        self._result = result

    def result(self):
        return self._result


def read_job(job: Job):
    """(cloud, None), or (None, the reason) for a file that cannot be read."""
    try:
        return read_cloud(job.source), None
    except CloudFileError as error:
        return None, str(error)
    except OSError as error:
        return None, f"cannot open: {error.strerror or error}"


def _process_batch(batch, settings, preview) -> list[dict]:
    """Denoise and write a batch of files, with their previews.

    Denoise and write a batch of (job, cloud), and each file's preview picture (preview: job ->
    its path, or None); a batch that fails is retried cloud by cloud, so one bad cloud fails only
    its own file.
    """
    began = time.perf_counter()
    try:
        results = _denoise_batch([cloud for _, cloud in batch], *settings)
    except Exception as error:
        if len(batch) > 1:
            return [record for one in batch for record in _process_batch([one], settings, preview)]
        job, cloud = batch[0]
        return [_record(job, "failed", points=len(cloud.points), error=f"{type(error).__name__}: {error}")]
    seconds = (time.perf_counter() - began) / len(batch)
    records = []
    for (job, cloud), (points, normals, decision) in zip(batch, results, strict=True):
        try:
            write_cloud(job.target, cloud, points, normals)
        except Exception as error:
            records.append(_record(job, "failed", points=len(cloud.points), error=f"cannot write: {error}"))
            continue
        record = {**_record(job, "done", points=len(cloud.points), seconds=seconds), **decision}
        picture = preview(job)
        if picture is not None:
            try:
                _write_preview(picture, cloud.points, points, f"{job.source}: {_describe(record)}")
            except Exception as error:
                record.update(status="failed", error=f"the output was written, but not its preview {picture}: {error}")
        records.append(record)
    return records


def _preview_paths(preview_dir: Path | None, output_dir: Path):
    """The function from a job to the path of its --preview picture.

    Job -> the path of its --preview picture (the output's path under the preview folder, plus
    .png), or None without --preview.
    """
    if preview_dir is None:
        return lambda job: None
    return lambda job: preview_dir / job.target.relative_to(output_dir).with_name(job.target.name + ".png")


def _write_preview(path: Path, before: np.ndarray, after: np.ndarray, title: str) -> None:
    """Write a file's before/after picture atomically.

    The before/after picture (points (N, 3) each), written to a temporary beside ``path`` and
    renamed into place, as the outputs are.
    """
    from .render import before_after

    with replaced_atomically(path) as temporary:
        before_after(temporary, before, after, title)


def _denoise_batch(clouds, k, device, dtype, switches, want_normals, max_tile_points=None):
    """Denoise clouds as one padded batch.

    Each is moved to its own unit frame in float64 first (bounding-box centre, largest half-width), so float32
    computing keeps the precision of coordinates far from the origin, and of any magnitude. Clouds of fewer than 3
    points pass through bit for bit. want_normals: :func:`_normals_wanted`'s; the normals are oriented cloud by
    cloud at the output points, in the files' units (the viewpoint's). A cloud of more than max_tile_points is
    denoised alone, tile by tile (:func:`rpca_torch.rpca_denoise_tiled`).
    """
    tiled = max_tile_points is not None and any(len(c.points) > max_tile_points for c in clouds)
    if tiled and len(clouds) > 1:
        settings = (k, device, dtype, switches, want_normals, max_tile_points)
        return [one for cloud in clouds for one in _denoise_batch([cloud], *settings)]
    frames = [_unit_frame(c.points) for c in clouds]
    lengths = torch.tensor([len(c.points) for c in clouds])
    padded = torch.zeros(len(clouds), int(lengths.max()), 3, dtype=dtype)
    for b, (cloud, (centre, radius)) in enumerate(zip(clouds, frames, strict=True)):
        padded[b, : len(cloud.points)] = torch.as_tensor((cloud.points - centre) / radius, dtype=dtype)
    given = switches.get("noise")  # in the files' units; each cloud is filtered in its own unit frame
    noise = None if given is None else [given / radius for _, radius in frames]
    with _decisions() as decisions:
        if switches.get("preset") == LEARNED_PRESET:
            net = RPCANet.pretrained(k, return_normals=True, noise=noise).to(device)
            with torch.no_grad():
                res = net(padded.to(device), lengths.to(device))
        elif tiled:
            given = {**switches, "noise": noise[0] if noise else None}
            res = rpca_denoise_tiled(padded[0].to(device), k, max_tile_points=max_tile_points, **given)
            res = RPCAResult(res.points[None], res.normals[None])
        else:
            res = rpca_denoise(padded.to(device), k, lengths.to(device), **{**switches, "noise": noise})
    points, normals = res.points.cpu().double().numpy(), res.normals.cpu().double().numpy()
    out = []
    for b, (cloud, (centre, radius)) in enumerate(zip(clouds, frames, strict=True)):
        n = len(cloud.points)
        denoised = cloud.points if n < 3 else points[b, :n] * radius + centre
        if not np.isfinite(denoised).all():
            raise OverflowError("the denoised coordinates exceed the float64 range")
        kept = None
        if want_normals:  # a cloud of fewer than 3 points has zero normals, none to turn
            kept = normals[b, :n] if n < 3 else _oriented(denoised, normals[b, :n], k, *want_normals)
        out.append((denoised, kept, _decision_fields(decisions.get(b), k, radius)))
    return out


def _oriented(points: np.ndarray, normals: np.ndarray, k: int | str, orient: str | None, viewpoint) -> np.ndarray:
    """A cloud's normals (L, 3) at its output points (L, 3) turned as --orient asks (as they are without it).

    The graph of mst, spectral, visibility and disambiguate has the filter's k neighbours (16 where k is chosen
    per cloud).
    """
    if orient is None:
        return normals
    size = k if isinstance(k, int) else 16
    return orient_normals(
        torch.from_numpy(points), torch.from_numpy(normals), size, method=orient, viewpoint=viewpoint
    ).numpy()


@contextmanager
def _decisions():
    """Collect the filter's :class:`rpca_torch.CloudDecision` records, by cloud, while in the block."""
    collected: dict[int, CloudDecision] = {}

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            decision = getattr(record, "decision", None)
            if decision is not None:
                collected[decision.cloud] = decision

    logger, handler = logging.getLogger("rpca_torch"), Collect(logging.INFO)
    level = logger.level
    logger.addHandler(handler)
    if not logger.isEnabledFor(logging.INFO):
        logger.setLevel(logging.INFO)
    try:
        yield collected
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _decision_fields(decision: CloudDecision | None, k: int | str, radius: float) -> dict:
    """A report record's account of what the filter did with a file.

    A report record's account of what the filter did: the k of its last pass (chosen, or --k),
    passes, noise sigma in the file's units (the filter saw the cloud scaled by 1 / radius) and
    the correction; for a cloud it passed through (fewer than 3 points) no k, no pass, no noise.
    """
    if decision is None:
        return {"k": None, "passes": 0, "noise": None, "bias_correction": False}
    return {
        "k": decision.k if decision.k is not None else k,
        "passes": decision.passes,
        "noise": float(f"{decision.noise * radius:.4g}"),
        "bias_correction": decision.bias_correction,
    }


def _describe(record: dict) -> str:
    """One line: what the filter did with a file (from its report record)."""
    size = f"k {record['k']}, " if record["k"] is not None else ""
    noise = f"noise sigma ~ {record['noise']:.3g}, " if record["noise"] is not None else ""
    correction = "bias correction applied" if record["bias_correction"] else "no bias correction"
    return f"{record['points']:,} points, {noise}{size}{record['passes']} pass(es), {correction}"


def _unit_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Bounding-box centre (3,) and largest half-width of points (N, 3), without overflow."""
    return unit_frame(points.min(0), points.max(0))


def _record(job: Job, status: str, points: int = 0, seconds: float = 0.0, error: str | None = None) -> dict:
    return {
        "path": str(job.source),
        "output": str(job.target),
        "status": status,
        "points": points,
        "seconds": round(seconds, 4),
        "error": error,
    }


def _progress(total: int | None, rank: int, world: int, unit: str = "file"):
    from tqdm import tqdm

    return tqdm(
        total=total, unit=unit, desc="denoising" if world == 1 else f"rank {rank}", position=rank, file=sys.stderr
    )


def _gather_records(records: list[dict], group) -> list[dict]:
    """All processes' records on rank 0 (over ``group``, None for one process), in file order."""
    if group is None:
        return sorted(records, key=lambda r: r["path"])
    import torch.distributed as dist

    gathered = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
    dist.gather_object(records, gathered, dst=0, group=group)
    dist.destroy_process_group()
    if gathered is None:
        return records
    return sorted((r for part in gathered for r in part), key=lambda r: r["path"])


def _summary(
    records: list[dict], seconds: float, world: int, quiet: bool, stopped: int | None, total: int, per_file: bool
) -> None:
    """Print the run's summary, the failures and an interruption.

    The summary line and, with per_file (--report), a line per file written (unless quiet), and
    always the failed files and an interruption.
    """
    count = {s: sum(r["status"] == s for r in records) for s in ("done", "skipped", "failed")}
    points = sum(r["points"] for r in records if r["status"] == "done")
    where = f" on {world} processes" if world > 1 else ""
    if stopped:
        print(
            f"rpca-denoise: stopped by {signal.Signals(stopped).name} after {len(records)} of {total} files",
            file=sys.stderr,
        )
    if not quiet:
        print(
            f"{count['done']} done, {count['skipped']} skipped, {count['failed']} failed; {points:,} points in "
            f"{seconds:.1f} s{where}",
            file=sys.stderr,
        )
        for r in records if per_file else ():
            if r["status"] == "done":
                print(f"  {r['path']}: {_describe(r)}, {r['seconds']:.2f} s", file=sys.stderr)
    for r in records:
        if r["status"] == "failed":
            print(f"  failed: {r['path']}: {r['error']}", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
