"""PyTorch3D Pointclouds through the filter (a minimal stand-in class: PyTorch3D has no wheel for
this torch), and Open3D clouds in and out (for real where Open3D is installed: it is not in the
test extra, since it needs a system library, libusb)."""

import pytest
import torch
from helpers import import_module, noisy_unit_sphere

from rpca_torch import RPCADenoiser, rpca_denoise
from rpca_torch.interop import from_open3d, is_pointclouds, to_open3d


class StandInPointclouds:
    """PyTorch3D's Pointclouds as far as rpca_torch reads it: padded points, counts, update_padded."""

    def __init__(self, points, normals=None):
        self.points_list, self.normals_list = points, normals

    def num_points_per_cloud(self):
        return torch.tensor([len(p) for p in self.points_list])

    def points_padded(self):
        padded = torch.zeros(
            len(self.points_list), max(len(p) for p in self.points_list), 3, dtype=self.points_list[0].dtype
        )
        for b, p in enumerate(self.points_list):
            padded[b, : len(p)] = p
        return padded

    def update_padded(self, new_points_padded, new_normals_padded=None):
        counts = self.num_points_per_cloud().tolist()
        unpad = lambda t: None if t is None else [t[b, :n] for b, n in enumerate(counts)]  # noqa: E731
        return StandInPointclouds(unpad(new_points_padded), unpad(new_normals_padded))


@pytest.fixture
def clouds():
    return StandInPointclouds([noisy_unit_sphere(n, 0.01, seed=n)[1] for n in (300, 200)])


def test_pointclouds_go_through_the_function_and_come_back_as_pointclouds(clouds):
    out = rpca_denoise(clouds, 12)
    assert isinstance(out, StandInPointclouds) and is_pointclouds(out)
    padded = rpca_denoise(clouds.points_padded(), 12, clouds.num_points_per_cloud())
    for b, n in enumerate((300, 200)):
        assert torch.equal(out.points_list[b], padded.points[b, :n]) and torch.equal(
            out.normals_list[b], padded.normals[b, :n]
        )
    with pytest.raises(ValueError, match="holds its own layout"):
        rpca_denoise(clouds, 12, lengths=torch.tensor([300, 200]))


def test_pointclouds_go_through_the_module_learnable_too(clouds):
    out = RPCADenoiser(k=12)(clouds)
    assert torch.equal(out.points_list[1], rpca_denoise(clouds, 12).points_list[1])
    learned = RPCADenoiser(k=12, learnable=True)
    loss = sum(p.square().sum() for p in learned(clouds).points_list)
    loss.backward()
    assert learned.shift_strength.grad is not None and torch.isfinite(learned.shift_strength.grad)


def test_a_tensor_is_not_mistaken_for_pointclouds():
    assert not is_pointclouds(torch.rand(5, 3)) and not is_pointclouds([torch.rand(5, 3)])


@pytest.fixture
def o3d():
    return import_module("open3d", "; Open3D needs the system's libusb: apt-get install libusb-1.0-0")


def test_open3d_legacy_round_trip_and_denoising(o3d):
    _, x = noisy_unit_sphere(500, 0.01, dtype=torch.float64)
    res = rpca_denoise(x, 12)
    colors = torch.rand(500, 3, dtype=torch.float64)
    cloud = to_open3d(res.points, res.normals, colors)
    assert isinstance(cloud, o3d.geometry.PointCloud) and cloud.has_normals() and cloud.has_colors()
    back = from_open3d(cloud)
    assert (
        torch.equal(back.points, res.points)
        and torch.equal(back.normals, res.normals)
        and torch.equal(back.colors, colors)
    )
    bare = from_open3d(to_open3d(x.float()))
    assert bare.normals is None and bare.colors is None and torch.equal(bare.points, x.float().double())


def test_open3d_tensor_api_shares_memory(o3d):
    _, x = noisy_unit_sphere(400, 0.01)
    res = rpca_denoise(x, 12)
    cloud = to_open3d(res.points, res.normals, tensor=True)
    assert isinstance(cloud, o3d.t.geometry.PointCloud) and "normals" in cloud.point
    back = from_open3d(cloud)
    assert back.points.dtype == torch.float32 and torch.equal(back.points, res.points) and back.colors is None
    res.points[0, 0] = 123.0  # no copy either way: the change shows through Open3D
    assert from_open3d(cloud).points[0, 0] == 123.0 and back.points[0, 0] == 123.0


def test_to_open3d_checks_shapes(o3d):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        to_open3d(torch.rand(5, 3), normals=torch.rand(4, 3))
