"""``rpca-denoise``: denoise point-cloud files from the command line, on one machine or many.

Exit status: 0 every file was written or skipped; 1 at least one file failed (see the summary or
--report); 2 a bad command line, no input files found, or an output folder that is an input's own
folder without --overwrite.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

import torch

from ._types import KNN_BACKENDS, WEIGHTINGS
from .data.io import FORMATS, CloudFileError, read_cloud, write_cloud
from .functional import rpca_denoise

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


@dataclass(frozen=True)
class Job:
    source: Path
    target: Path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rpca-denoise",
        description="Denoise point clouds with the robust-PCA filter of Leal Narvaez & Leal Narvaez (GRAPP 2006). "
        "Each output keeps its input's relative path and name; every attribute besides the coordinates "
        "(colours, intensity, classification, ...) is carried through unchanged.",
        epilog="Exit status: 0 all files written or skipped, 1 some files failed, 2 bad command line or refused output folder. "
        "Under torchrun (RANK/WORLD_SIZE set) each process takes a disjoint share of the files.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="files, folders or glob patterns (" + ", ".join(sorted(FORMATS)) + ")")
    parser.add_argument("-o", "--output-dir", required=True, type=Path, default=argparse.SUPPRESS, help="folder for the denoised files")
    parser.add_argument("-r", "--recursive", action="store_true", help="search folders recursively")
    parser.add_argument("--k", type=int, default=16, help="neighbourhood size")
    parser.add_argument("--weighting", choices=WEIGHTINGS, default="inverse", help="robust 1/d weights or uniform (classic PCA)")
    parser.add_argument("--no-shift", action="store_true", help="turn off the feature-preserving shift")
    parser.add_argument("--no-shrink", action="store_true", help="turn off the shrinkage prevention")
    parser.add_argument("--no-bias-correction", action="store_true", help="one pass instead of the bootstrap correction 2F(P) - F(F(P))")
    parser.add_argument("--knn-backend", choices=KNN_BACKENDS, default="auto", help="neighbour search")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (under torchrun, cuda means cuda:LOCAL_RANK)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32", help="compute precision (coordinates are centred per file first, so float32 keeps the file's precision)")
    parser.add_argument("--batch-size", type=int, default=1, help="clouds denoised together as one padded batch")
    parser.add_argument("--workers", type=int, default=0, help="processes reading files ahead of the filter (0: read in the main process)")
    parser.add_argument("--normals", action="store_true", help="also write the estimated normals (nx ny nz)")
    parser.add_argument("--format", choices=sorted({s.lstrip(".") for s in FORMATS}), help="output format (default: the input's)")
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--skip-existing", action="store_true", help="leave outputs that already exist (resume an interrupted run)")
    existing.add_argument("--overwrite", action="store_true", help="replace existing outputs; also allows writing into an input's own folder (never over an input)")
    parser.add_argument("--report", type=Path, help="write a JSON line per file: path, status, points, seconds, error")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar and no summary")
    return parser


def collect_jobs(inputs: Sequence[str], output_dir: Path, recursive: bool, fmt: Optional[str]) -> List[Job]:
    """Input files, each with its target: the output folder plus its path relative to the folder it
    was found in (a file or glob match: its own folder). Sorted, without duplicates."""
    jobs = {}
    for pattern in inputs:
        path = Path(pattern)
        if path.is_dir():
            matches = path.rglob("*") if recursive else path.glob("*")
            found = [(m, path) for m in matches if m.is_file()]
        elif path.exists():
            found = [(path, path.parent)]
        else:
            found = [(Path(m), Path(m).parent) for m in glob.glob(pattern, recursive=recursive) if Path(m).is_file()]
        for file, base in found:
            if file.suffix.lower() not in FORMATS or file.name.startswith("."):
                continue
            relative = file.resolve().relative_to(base.resolve())
            target = output_dir / relative
            if fmt:
                target = target.with_suffix("." + fmt)
            jobs.setdefault(file.resolve(), Job(file, target))
    return sorted(jobs.values(), key=lambda j: str(j.source))


class CloudFiles(torch.utils.data.Dataset):
    """Reads the clouds of the jobs; a file that cannot be read yields its error instead."""

    def __init__(self, jobs: List[Job]) -> None:
        self.jobs = jobs

    def __len__(self) -> int:
        return len(self.jobs)

    def __getitem__(self, index: int):
        try:
            return index, read_cloud(self.jobs[index].source), None
        except CloudFileError as error:
            return index, None, str(error)
        except OSError as error:
            return index, None, f"cannot open: {error.strerror or error}"


def _collate(items):
    return items


def distributed_share(jobs: List[Job]):
    """(rank, world size, local rank, this process's jobs): every world-size-th file, deterministic."""
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    return rank, world, int(os.environ.get("LOCAL_RANK", 0)), jobs[rank::world]


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.k < 3 or args.batch_size < 1 or args.workers < 0:
        parser.error("--k must be >= 3, --batch-size >= 1 and --workers >= 0")
    jobs = collect_jobs(args.inputs, args.output_dir, args.recursive, args.format)
    if not jobs:
        print("rpca-denoise: no point-cloud files found in " + " ".join(args.inputs), file=sys.stderr)
        return EXIT_USAGE
    output = args.output_dir.resolve()
    own_folders = {j.source.resolve().parent for j in jobs}
    if output in own_folders and not args.overwrite:
        print(f"rpca-denoise: refusing to write into {args.output_dir}, the folder of an input; pass --overwrite to allow it", file=sys.stderr)
        return EXIT_USAGE

    rank, world, local_rank, share = distributed_share(jobs)
    device = torch.device(f"cuda:{local_rank}" if args.device == "cuda" and world > 1 else args.device)
    dtype = getattr(torch, args.dtype)
    switches = dict(weighting=args.weighting, shift=not args.no_shift, shrink=not args.no_shrink, bias_correction=not args.no_bias_correction, knn_backend=args.knn_backend)

    records, todo = [], []
    inputs = {j.source.resolve() for j in jobs}
    for job in share:
        if job.target.resolve() in inputs:
            records.append(_record(job, "failed", error="the output would replace an input file"))
        elif job.target.exists() and args.skip_existing:
            records.append(_record(job, "skipped"))
        elif job.target.exists() and not args.overwrite:
            records.append(_record(job, "failed", error="the output exists; pass --skip-existing or --overwrite"))
        else:
            todo.append(job)

    start = time.perf_counter()
    loader = torch.utils.data.DataLoader(CloudFiles(todo), batch_size=args.batch_size, num_workers=args.workers, collate_fn=_collate)
    progress = None if args.quiet else _progress(len(todo), rank, world)
    points_done = 0
    for batch in loader:
        readable = [(todo[i], cloud) for i, cloud, error in batch if error is None]
        for i, _, error in batch:
            if error is not None:
                records.append(_record(todo[i], "failed", error=error))
        began = time.perf_counter()
        try:
            results = _denoise_batch([c for _, c in readable], args.k, device, dtype, switches, args.normals) if readable else []
            failure = None
        except Exception as error:  # one bad batch must not stop the run
            results, failure = [], f"{type(error).__name__}: {error}"
        seconds = (time.perf_counter() - began) / max(1, len(readable))
        for n, (job, cloud) in enumerate(readable):
            if failure is not None:
                records.append(_record(job, "failed", points=len(cloud.points), error=failure))
                continue
            try:
                write_cloud(job.target, cloud, *results[n])
                records.append(_record(job, "done", points=len(cloud.points), seconds=seconds))
                points_done += len(cloud.points)
            except Exception as error:
                records.append(_record(job, "failed", points=len(cloud.points), error=f"cannot write: {error}"))
        if progress is not None:
            progress.update(len(batch))
            progress.set_postfix_str(f"{points_done / max(time.perf_counter() - start, 1e-9):,.0f} points/s")
    if progress is not None:
        progress.close()

    records = _gather_records(records, rank, world)
    if rank == 0:
        if args.report:
            _write_report(args.report, records)
        if not args.quiet:
            _summary(records, time.perf_counter() - start, world)
    return EXIT_FAILED if any(r["status"] == "failed" for r in records) else EXIT_OK


def _denoise_batch(clouds, k, device, dtype, switches, want_normals):
    """Denoise clouds as one padded batch; each is centred on its own bounding-box centre in float64
    first, so float32 computing keeps coordinates far from the origin exact."""
    centres = [(c.points.max(0) + c.points.min(0)) / 2 for c in clouds]
    lengths = torch.tensor([len(c.points) for c in clouds])
    padded = torch.zeros(len(clouds), int(lengths.max()), 3, dtype=dtype)
    for b, (cloud, centre) in enumerate(zip(clouds, centres)):
        padded[b, : len(cloud.points)] = torch.as_tensor(cloud.points - centre, dtype=dtype)
    res = rpca_denoise(padded.to(device), k, lengths.to(device), **switches)
    points, normals = res.points.cpu().double().numpy(), res.normals.cpu().double().numpy()
    out = []
    for b, (cloud, centre) in enumerate(zip(clouds, centres)):
        n = len(cloud.points)
        out.append((points[b, :n] + centre, normals[b, :n] if want_normals else None))
    return out


def _record(job: Job, status: str, points: int = 0, seconds: float = 0.0, error: Optional[str] = None) -> dict:
    return {"path": str(job.source), "output": str(job.target), "status": status, "points": points, "seconds": round(seconds, 4), "error": error}


def _progress(total: int, rank: int, world: int):
    from tqdm import tqdm

    return tqdm(total=total, unit="file", desc="denoising" if world == 1 else f"rank {rank}", position=rank, file=sys.stderr)


def _gather_records(records: List[dict], rank: int, world: int) -> List[dict]:
    """All processes' records on rank 0 (torch.distributed with the gloo backend), in file order."""
    if world == 1:
        return sorted(records, key=lambda r: r["path"])
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    gathered = [None] * world if rank == 0 else None
    dist.gather_object(records, gathered, dst=0)
    dist.destroy_process_group()
    if rank != 0:
        return records
    return sorted((r for part in gathered for r in part), key=lambda r: r["path"])


def _write_report(path: Path, records: List[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        for record in records:
            f.write(json.dumps(record) + "\n")


def _summary(records: List[dict], seconds: float, world: int) -> None:
    count = {s: sum(r["status"] == s for r in records) for s in ("done", "skipped", "failed")}
    points = sum(r["points"] for r in records if r["status"] == "done")
    where = f" on {world} processes" if world > 1 else ""
    print(f"{count['done']} done, {count['skipped']} skipped, {count['failed']} failed; {points:,} points in {seconds:.1f} s{where}", file=sys.stderr)
    for r in records:
        if r["status"] == "failed":
            print(f"  failed: {r['path']}: {r['error']}", file=sys.stderr)


if __name__ == "__main__":
    raise SystemExit(main())
