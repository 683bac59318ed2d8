"""Denoisers to compare against, all called as f(points (N, 3) float64 numpy, k) -> (N, 3).

- bilateral_filter: the bilateral filter for point clouds (Digne & de Franchis, IPOL 2017), our
  torch implementation: p' = p + n_p sum_q w_d w_n <n_p, q - p> / sum_q w_d w_n over the k nearest
  q, with PCA normals n_p, Gaussian w_d of |q - p| (sigma = half the k-th neighbour distance) and
  w_n of <n_p, q - p> (sigma = their standard deviation); one iteration.
- cgal_jet_smooth: CGAL's jet_smooth_point_set(k) (quadric jets, its defaults), from the `cgal` package.
- cgal_bilateral_smooth: CGAL's bilateral_smooth_point_set(k, sharpness_angle=25) three times on
  jet_estimate_normals(k) normals, the settings of CGAL's own bilateral smoothing example.
- PCLWorker: PCL's MovingLeastSquares (polynomial order 2, its default) through Debian's python3-pcl
  in /usr/bin/python3; PCL searches a radius: the mean distance to the k-th neighbour, or one given.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import torch
from scipy.spatial import cKDTree

from rpca_torch.linalg import smallest_eigenpair


def bilateral_filter(points: np.ndarray, k: int) -> np.ndarray:
    x = torch.as_tensor(points)
    _, idx = cKDTree(points).query(points, k=k, workers=-1)
    idx = torch.as_tensor(idx)
    offsets = x[idx] - x[:, None]  # (N, k, 3)
    centred = offsets - offsets.mean(1, keepdim=True)
    _, normal = smallest_eigenpair(centred.transpose(1, 2) @ centred, "closed_form")
    height = (offsets * normal[:, None]).sum(-1)  # (N, k)
    dist = offsets.norm(dim=-1)
    sigma_d = dist[:, -1:].clamp_min(1e-12) / 2
    sigma_n = height.std(dim=1, keepdim=True).clamp_min(1e-12)
    w = torch.exp(-((dist / sigma_d) ** 2) / 2 - (height / sigma_n) ** 2 / 2)
    delta = (w * height).sum(1) / w.sum(1)
    return (x + delta[:, None] * normal).numpy()


def _cgal_point_set(points: np.ndarray):
    from CGAL.CGAL_Point_set_3 import Point_set_3

    ps = Point_set_3()
    ps.insert_range(points.ravel().tolist())
    return ps


def _cgal_points(ps) -> np.ndarray:
    return np.array([[p.x(), p.y(), p.z()] for p in ps.points()])


def cgal_available() -> bool:
    try:
        import CGAL.CGAL_Point_set_processing_3  # noqa: F401
    except ImportError:
        return False
    return True


def cgal_jet_smooth(points: np.ndarray, k: int) -> np.ndarray:
    from CGAL.CGAL_Point_set_processing_3 import jet_smooth_point_set

    ps = _cgal_point_set(points)
    jet_smooth_point_set(ps, k)
    return _cgal_points(ps)


def cgal_bilateral_smooth(points: np.ndarray, k: int) -> np.ndarray:
    from CGAL.CGAL_Point_set_processing_3 import bilateral_smooth_point_set, jet_estimate_normals

    ps = _cgal_point_set(points)
    ps.add_normal_map()
    jet_estimate_normals(ps, k)
    for _ in range(3):
        bilateral_smooth_point_set(ps, k, sharpness_angle=25)
    return _cgal_points(ps)


_PCL_WORKER = """
import sys, time, numpy as np, pcl
for line in sys.stdin:
    source, target, radius = line.split()
    cloud = pcl.PointCloud(np.load(source).astype(np.float32))
    mls = cloud.make_moving_least_squares()
    mls.set_search_radius(float(radius))
    mls.set_polynomial_order(2)
    mls.set_polynomial_fit(True)
    start = time.perf_counter()
    out = mls.process()
    seconds = time.perf_counter() - start
    np.save(target, np.asarray(out).astype(np.float64))
    print(seconds, flush=True)
"""


class PCLWorker:
    """One /usr/bin/python3 process with python3-pcl, fed clouds through files (PCL has no wheel)."""

    def __init__(self) -> None:
        self.tmp = TemporaryDirectory()
        self.proc: subprocess.Popen | None = None
        if (
            Path("/usr/bin/python3").exists()
            and subprocess.run(["/usr/bin/python3", "-c", "import pcl"], capture_output=True).returncode == 0
        ):
            self.proc = subprocess.Popen(
                ["/usr/bin/python3", "-c", _PCL_WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
            )

    @property
    def available(self) -> bool:
        return self.proc is not None

    def __call__(self, points: np.ndarray, k: int) -> np.ndarray:
        """MLS with the search radius set to the mean distance to the k-th neighbour."""
        radius = float(np.mean(cKDTree(points).query(points[:: max(1, len(points) // 2000)], k=k)[0][:, -1]))
        return self.with_radius(points, radius)

    def with_radius(self, points: np.ndarray, radius: float) -> np.ndarray:
        source, target = Path(self.tmp.name) / "in.npy", Path(self.tmp.name) / "out.npy"
        np.save(source, points)
        self.proc.stdin.write(f"{source} {target} {radius}\n")
        self.proc.stdin.flush()
        self.seconds = float(self.proc.stdout.readline())
        return np.load(target)  # PCL may drop points it cannot fit; the metrics need no correspondence

    def close(self) -> None:
        if self.proc is not None:
            self.proc.stdin.close()
            self.proc.wait()
        self.tmp.cleanup()


__all__ = ["PCLWorker", "bilateral_filter", "cgal_available", "cgal_bilateral_smooth", "cgal_jet_smooth"]
