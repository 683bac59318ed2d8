from types import SimpleNamespace

import pytest
import torch
from helpers import require_module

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
