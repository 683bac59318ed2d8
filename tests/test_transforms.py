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
    loader = torch.utils.data.DataLoader(
        [SimpleNamespace(pos=c) for c in clouds], batch_size=None, collate_fn=RPCADenoise(k=6)
    )
    for cloud, sample in zip(clouds, loader, strict=True):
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

    clouds = [
        unit_sphere(300, generator, torch.float32) + 0.01 * torch.randn(300, 3, generator=generator) for _ in range(3)
    ]
    batch = Batch.from_data_list([Data(pos=c) for c in clouds])
    out = RPCADenoise(k=8)(batch)
    for cloud, denoised in zip(clouds, out.pos.split(300), strict=True):
        torch.testing.assert_close(denoised, rpca_denoise(cloud, 8).points, rtol=0, atol=1e-6)


def test_is_a_pyg_transform_that_composes_and_runs_in_workers(generator):
    require_module("torch_geometric")
    from torch_geometric.data import Data
    from torch_geometric.loader import DataLoader
    from torch_geometric.transforms import BaseTransform, Compose, NormalizeScale

    from rpca_torch import RPCADenoise as exported

    assert exported is RPCADenoise and issubclass(RPCADenoise, BaseTransform)
    clouds = [unit_sphere(200, generator, torch.float32) for _ in range(4)]
    transform = Compose([NormalizeScale(), RPCADenoise(k=8, normals=True)])
    dataset = [transform(Data(pos=c)) for c in clouds]
    for cloud, sample in zip(clouds, dataset, strict=True):
        assert torch.equal(sample.pos, rpca_denoise(NormalizeScale()(Data(pos=cloud)).pos, 8).points)
    loaded = list(DataLoader(dataset, batch_size=2, num_workers=2))
    assert len(loaded) == 2 and loaded[0].pos.shape == (400, 3) and loaded[0].normal.shape == (400, 3)


def test_true_normals_are_not_silently_replaced(generator):
    require_module("torch_geometric")
    from torch_geometric.data import Data

    data = Data(pos=torch.rand(100, 3, generator=generator), normal=torch.ones(100, 3))
    with pytest.raises(ValueError, match="overwrite_normals=True"):
        RPCADenoise(k=8, normals=True)(data)
    beside = RPCADenoise(k=8, normals=True, normal_key="estimated_normal")(data)
    assert torch.equal(beside.normal, data.normal) and beside.estimated_normal.shape == (100, 3)
    replaced = RPCADenoise(k=8, normals=True, overwrite_normals=True)(data)
    assert not torch.equal(replaced.normal, data.normal) and torch.equal(data.normal, torch.ones(100, 3))


def test_hetero_data_needs_node_types(generator):
    require_module("torch_geometric")
    from torch_geometric.data import HeteroData

    data = HeteroData()
    data["scan"].pos = torch.rand(120, 3, generator=generator)
    data["label"].x = torch.rand(5, 2, generator=generator)
    with pytest.raises(TypeError, match="node_types"):
        RPCADenoise(k=8)(data)
    out = RPCADenoise(k=8, node_types=["scan"])(data)
    assert torch.equal(out["scan"].pos, rpca_denoise(data["scan"].pos, 8).points) and torch.equal(
        out["label"].x, data["label"].x
    )


def test_without_pyg_it_is_a_plain_callable_with_the_same_behaviour(generator, monkeypatch):
    """The module loaded as if PyG were missing (a separate copy, so the real class is untouched)."""
    import importlib.util
    from pathlib import Path

    import rpca_torch.transforms

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "torch_geometric" else find_spec(name, *a)
    )
    spec = importlib.util.spec_from_file_location(
        "rpca_torch._transforms_without_pyg", Path(rpca_torch.transforms.__file__)
    )
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "rpca_torch"
    spec.loader.exec_module(module)
    assert [c.__module__ for c in module.RPCADenoise.__mro__[1:-1]] == ["rpca_torch._transforms_without_pyg"]
    data = SimpleNamespace(pos=torch.rand(100, 3, generator=generator))
    out = module.RPCADenoise(k=8, normals=True)(data)
    assert out is not data and torch.equal(out.pos, rpca_denoise(data.pos, 8).points) and not hasattr(data, "normal")
