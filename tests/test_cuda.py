"""The same filter on CUDA (run by .ci/gpu_check.sh on a GPU machine; skipped without a GPU)."""

import pytest
import torch
from helpers import require_module, unit_sphere

from rpca_torch import RPCADenoiser, knn, rpca_denoise

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.fixture
def cloud(generator):
    clean = unit_sphere(2000, generator)
    return clean + 0.01 * torch.randn(clean.shape, generator=generator, dtype=clean.dtype)


@pytest.mark.parametrize("backend", ["brute", "torch_cluster"])
def test_knn_on_cuda_matches_cpu(cloud, backend):
    if backend == "torch_cluster":
        require_module("torch_cluster")
    idx = knn(cloud.cuda(), 16, backend=backend)
    assert idx.device.type == "cuda"
    assert torch.equal(idx.cpu(), knn(cloud, 16, backend="kdtree"))


@pytest.mark.parametrize("solver", ["eigh", "closed_form"])
def test_denoise_on_cuda_matches_cpu(cloud, solver):
    out = rpca_denoise(cloud.cuda(), 16, eigen_solver=solver)
    assert out.points.device.type == "cuda"
    torch.testing.assert_close(
        out.points.cpu(), rpca_denoise(cloud, 16, eigen_solver=solver).points, rtol=0, atol=1e-10
    )


def test_padded_batch_and_gradients_on_cuda(cloud):
    x = torch.stack([cloud, cloud.flip(0)]).float().cuda().requires_grad_()
    lengths = torch.tensor([2000, 1500], device="cuda")
    out = RPCADenoiser(k=16)(x, lengths=lengths)
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    torch.testing.assert_close(
        out[1, :1500].cpu(), rpca_denoise(x[1, :1500].detach().cpu(), 16).points, rtol=0, atol=1e-5
    )


def test_half_precision_on_cuda(cloud):
    out = rpca_denoise(cloud.half().cuda(), 16).points
    assert out.dtype == torch.float16 and torch.isfinite(out).all()


def test_knn_points_on_cuda_matches_cpu(cloud):
    from rpca_torch.neighbors import knn_points

    p1, p2 = cloud[None, :500], cloud[None, 500:]
    on_gpu = knn_points(p1.cuda(), p2.cuda(), K=4)
    on_cpu = knn_points(p1, p2, K=4)
    assert torch.equal(on_gpu.idx.cpu(), on_cpu.idx)
    torch.testing.assert_close(on_gpu.dists.cpu(), on_cpu.dists)


def test_rpcanet_on_cuda_matches_cpu_with_gradients(cloud):
    """At a given k; k="auto" picks the same size on both devices and then runs it."""
    from rpca_torch import RPCANet

    net = RPCANet.pretrained(k=48)
    x = cloud.float()
    expected = net(x)
    net = net.cuda()
    moved = x.cuda().requires_grad_()
    out = net(moved)
    torch.testing.assert_close(out.cpu(), expected, rtol=0, atol=1e-4)
    chooser = RPCANet.pretrained()
    on_cpu = chooser._chosen_sizes(x[None], torch.tensor([len(x)]))
    assert torch.equal(chooser.cuda()._chosen_sizes(x[None].cuda(), torch.tensor([len(x)]).cuda()).cpu(), on_cpu)
    out.square().sum().backward()
    assert moved.grad.device.type == "cuda" and torch.isfinite(moved.grad).all()
