from types import SimpleNamespace

import pytest
import torch
from helpers import require_module, unit_sphere

from rpca_torch import rpca_denoise
from rpca_torch.transforms import RPCADenoise


def test_tensor(generator):
    x = torch.rand(200, 3, generator=generator)
    assert torch.equal(RPCADenoise(k=8)(x), rpca_denoise(x, 8).points)


def test_object_with_pos_is_copied_not_modified(generator):
    pos = torch.rand(150, 3, generator=generator)
    data = SimpleNamespace(pos=pos, y=torch.tensor([3]))
    out = RPCADenoise(k=8, normals=True, bias_correction=False)(data)
    assert out is not data and data.pos is pos and not hasattr(data, "normal")
    res = rpca_denoise(pos, 8, bias_correction=False)
    assert torch.equal(out.pos, res.points) and torch.equal(out.normal, res.normals) and out.y is data.y


def test_in_a_dataloader(generator):
    clouds = [torch.rand(100, 3, generator=generator) for _ in range(4)]
    loader = torch.utils.data.DataLoader([SimpleNamespace(pos=c) for c in clouds], batch_size=None, collate_fn=RPCADenoise(k=6))
    for cloud, sample in zip(clouds, loader):
        assert torch.equal(sample.pos, rpca_denoise(cloud, 6).points)


def test_pyg_data(generator):
    require_module("torch_geometric")
    from torch_geometric.data import Data

    data = Data(pos=torch.rand(100, 3, generator=generator), y=torch.tensor([1]))
    out = RPCADenoise(k=8, normals=True)(data)
    assert isinstance(out, Data) and out.pos.shape == (100, 3) and out.normal.shape == (100, 3)
    assert torch.equal(out.pos, rpca_denoise(data.pos, 8).points) and "normal" not in data


def test_repr_and_validation():
    assert repr(RPCADenoise(k=12, normals=True, shift=False)) == "RPCADenoise(k=12, normals=True, shift=False)"
    with pytest.raises(ValueError, match=">= 3"):
        RPCADenoise(k=2)
    with pytest.raises(TypeError, match="'pos' attribute"):
        RPCADenoise()([1, 2, 3])


def test_pyg_batch_keeps_clouds_apart(generator):
    """Overlapping spheres in one PyG Batch: each is denoised alone, as with batch=... directly."""
    require_module("torch_geometric")
    from torch_geometric.data import Batch, Data

    clouds = [unit_sphere(300, generator, torch.float32) + 0.01 * torch.randn(300, 3, generator=generator) for _ in range(3)]
    batch = Batch.from_data_list([Data(pos=c) for c in clouds])
    out = RPCADenoise(k=8)(batch)
    for cloud, denoised in zip(clouds, out.pos.split(300)):
        torch.testing.assert_close(denoised, rpca_denoise(cloud, 8).points, rtol=0, atol=1e-6)


def test_importing_main_runs_nothing():
    import importlib

    importlib.import_module("rpca_torch.__main__")
