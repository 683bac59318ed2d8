import pytest
import torch
from helpers import require_module


@pytest.fixture(params=["brute", "kdtree", "torch_cluster", "grid"])
def backend(request):
    """Every k-NN backend; torch_cluster only where installed (required under CI)."""
    if request.param == "torch_cluster":
        require_module("torch_cluster")
    return request.param


# Every device this machine has: the core test files run on each (kornia's device fixture).
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture
def backend_on_device(backend, device):
    """(backend, device) for every backend that runs on the device (cKDTree is CPU only)."""
    if backend == "kdtree" and device.type != "cpu":
        pytest.skip("the kdtree backend is CPU only")
    return backend, device


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(0)
