import pytest
import torch
from helpers import require_module


@pytest.fixture(params=["brute", "kdtree", "pykdtree", "torch_cluster", "grid"])
def backend(request):
    """Every k-NN backend; the optional ones only where installed (required under CI)."""
    if request.param in ("torch_cluster", "pykdtree"):
        require_module(request.param)
    return request.param


# Every device this machine has: the core test files run on each (kornia's device fixture).
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture
def backend_on_device(backend, device):
    """(backend, device) for every backend that runs on the device (cKDTree is CPU only)."""
    if backend in ("kdtree", "pykdtree") and device.type != "cpu":
        pytest.skip(f"the {backend} backend is CPU only")
    return backend, device


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(0)
