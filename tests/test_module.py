import pickle

import pytest
import torch
from helpers import noisy_unit_sphere, unit_sphere

from rpca_torch import OPTION_NAMES, DenoiseOptions, FilterParams, RPCADenoiser, rpca_denoise


@pytest.fixture
def cloud(generator):
    clean = unit_sphere(400, generator, torch.float32)
    return clean + 0.01 * torch.randn(clean.shape, generator=generator)


@pytest.mark.parametrize(
    "switches",
    [{}, {"weighting": "uniform", "shift": False}, {"shrink": False, "bias_correction": False}],
)
def test_module_equals_function(cloud, switches, device):
    den = RPCADenoiser(k=12, **switches).to(device)
    cloud = cloud.to(device)
    torch.testing.assert_close(den(cloud), rpca_denoise(cloud, 12, **switches).points, rtol=0, atol=0)


def test_module_with_lengths_and_batch(cloud, device):
    den, cloud = RPCADenoiser(k=8).to(device), cloud.to(device)
    padded = torch.stack([cloud, cloud.flip(0)])
    lengths = torch.tensor([400, 150], device=device)
    torch.testing.assert_close(den(padded, lengths=lengths), rpca_denoise(padded, 8, lengths).points)
    batch = torch.repeat_interleave(torch.tensor([0, 1]), torch.tensor([250, 150])).to(device)
    torch.testing.assert_close(den(cloud, batch=batch), rpca_denoise(cloud, 8, batch=batch).points)


def test_repr_shows_engineering_options_only_when_set():
    assert repr(RPCADenoiser(chunk_size=1024, recompute_knn=False)).endswith(
        "knn_backend='auto', chunk_size=1024, recompute_knn=False)"
    )


def test_module_passes_every_option(cloud):
    den = RPCADenoiser(k=8, eigen_solver="eigh", chunk_size=50, recompute_knn=False)
    expected = rpca_denoise(cloud, 8, eigen_solver="eigh", chunk_size=50, recompute_knn=False).points
    assert torch.equal(den(cloud), expected)


# A value other than the default for every option, valid with the others at their defaults.
NON_DEFAULT = {
    "k": 9,
    "weighting": "uniform",
    "shift": False,
    "shrink": False,
    "bias_correction": "auto",
    "knn_backend": "kdtree",
    "eigen_solver": "eigh",
    "chunk_size": 77,
    "recompute_knn": False,
    "iterations": 2,
    "k_candidates": (8, 12),
    "k_criterion": "eigenentropy",
    "sharpness_angle": 30.0,
    "noise": 0.01,
    "spread": 2,
    "params": FilterParams(weight_exponent=2.0),
}


def test_every_option_is_declared_once_and_reaches_the_filter(cloud, monkeypatch):
    """Each field of DenoiseOptions is an attribute of the module, shown in its repr when set, and
    passed to rpca_denoise by forward: adding an option to DenoiseOptions is all the module needs."""
    assert set(NON_DEFAULT) == set(OPTION_NAMES)
    defaults = DenoiseOptions()
    for name in OPTION_NAMES:
        value = NON_DEFAULT[name]
        extra = {"sharpness_angle": {"shift": True, "shrink": True}, "noise": {"k": "auto"}}.get(name, {})
        module = RPCADenoiser(**{name: value, **extra}) if name != "k" else RPCADenoiser(value)
        assert getattr(module, name) == value and getattr(defaults, name) != value, name
        assert f"{name}={value!r}" in repr(module), name
        seen = {}
        monkeypatch.setattr(
            "rpca_torch.module.rpca_denoise",
            lambda x, seen=seen, **options: seen.update(options) or rpca_denoise(x, **options),
        )
        module(cloud)
        assert seen[name] == value and set(seen) == set(OPTION_NAMES) | {"lengths", "batch"}, name


def test_options_after_k_are_keyword_only_and_unknown_ones_are_named():
    with pytest.raises(TypeError):
        RPCADenoiser(16, "uniform")
    with pytest.raises(TypeError, match="unknown option\\(s\\) 'kk'; the options are k, weighting"):
        RPCADenoiser(kk=3)
    with pytest.raises(TypeError, match="unknown option\\(s\\) 'shfit'"):
        rpca_denoise(torch.rand(50, 3), 8, shfit=False)


def test_module_holds_no_state_and_pickles():
    den = RPCADenoiser(k=10, weighting="uniform")
    assert list(den.parameters()) == [] and den.state_dict() == {}
    assert repr(pickle.loads(pickle.dumps(den))) == repr(den)


def test_repr_names_every_hyperparameter():
    assert repr(RPCADenoiser(k=10, shrink=False, knn_backend="kdtree")) == (
        "RPCADenoiser(k=10, weighting='inverse', shift=True, shrink=False, bias_correction=True, knn_backend='kdtree')"
    )


def test_in_a_sequential_with_gradients(cloud, device):
    model = torch.nn.Sequential(RPCADenoiser(k=8), torch.nn.Linear(3, 4)).to(device)
    x = cloud.to(device).clone().requires_grad_()
    model(x).sum().backward()
    assert x.grad.shape == x.shape and torch.isfinite(x.grad).all()
    assert model[1].weight.grad is not None


def test_follows_dtype(cloud):
    den = RPCADenoiser(k=8).double()
    assert den(cloud.double()).dtype == torch.float64


def test_compiled_equals_eager(cloud):
    den = RPCADenoiser(k=12, knn_backend="brute")
    compiled = torch.compile(den)
    torch.testing.assert_close(compiled(cloud), den(cloud), rtol=1e-5, atol=1e-5)


def test_compile_sees_the_filter_as_one_opaque_call(cloud):
    """Dynamo does not trace into the filter (it would break the graph at every data-dependent step)."""

    class Head(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.denoise, self.linear = RPCADenoiser(k=12), torch.nn.Linear(3, 4)

        def forward(self, x):
            return self.linear(self.denoise(x)).relu().amax(0)

    explained = torch._dynamo.explain(Head())(cloud)
    assert explained.graph_count == 1 and explained.graph_break_count == 0, explained.break_reasons
    torch._dynamo.reset()


class TestGraphCapture:
    """A11: captures that would freeze the example's neighbourhoods refuse with the reason."""

    def test_jit_script_refuses(self):
        with pytest.raises(RuntimeError, match="cannot be captured by torch.jit.script"):
            torch.jit.script(RPCADenoiser())

    def test_jit_trace_refuses(self):
        with pytest.raises(RuntimeError, match="cannot be captured by torch.jit.trace"):
            torch.jit.trace(RPCADenoiser(knn_backend="kdtree"), (torch.rand(300, 3),))

    @pytest.mark.parametrize("strict", [False, True])
    def test_export_refuses(self, strict):
        """Non-strict export raises our error; strict export wraps it in Dynamo's, message included."""
        with pytest.raises(Exception, match="cannot be captured by torch.export"):
            torch.export.export(RPCADenoiser(), (torch.rand(300, 3),), strict=strict)


class TestLearnable:
    def test_parameters_start_at_the_paper_and_get_gradients(self, device):
        x = noisy_unit_sphere(500, 0.01)[1].to(device)
        learned = RPCADenoiser(k=12, learnable=True, iterations=2).to(device)
        assert {n for n, _ in learned.named_parameters()} == {
            "weight_exponent",
            "shift_strength",
            "shrink_strength",
            "bias_strength",
            "step_sizes",
        }
        paper = RPCADenoiser(k=12, iterations=2)
        torch.testing.assert_close(learned(x), paper(x), rtol=0, atol=1e-5)
        learned(x).norm(dim=-1).sub(1).square().mean().backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in learned.parameters())

    def test_gradcheck_in_the_strengths(self, generator, device):
        x = torch.rand(30, 3, generator=generator, dtype=torch.float64).to(device)
        x[:, 2] *= 0.2

        def f(alpha, shift, shrink, bias, step):
            return rpca_denoise(x, 6, params=FilterParams(alpha, shift, shrink, bias, [step])).points

        values = [
            torch.tensor(v, dtype=torch.float64, device=device, requires_grad=True) for v in (1.3, 0.8, 0.7, 0.5, 0.9)
        ]
        assert torch.autograd.gradcheck(f, values)

    def test_a_few_steps_of_training_lower_the_loss(self):
        clean, x = noisy_unit_sphere(3000, 0.02, seed=5)
        model = RPCADenoiser(k=16, learnable=True)
        optimiser = torch.optim.Adam(model.parameters(), lr=0.05)
        losses = []
        for _ in range(15):
            loss = (model(x).norm(dim=-1) - 1).square().mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        assert losses[-1] < 0.8 * losses[0]

    def test_learnable_needs_integer_iterations(self):
        with pytest.raises(ValueError, match="integer number of iterations"):
            RPCADenoiser(learnable=True, iterations="auto")

    def test_state_dict_round_trip(self):
        model = RPCADenoiser(learnable=True, iterations=2)
        with torch.no_grad():
            model.bias_strength.fill_(0.25)
        again = RPCADenoiser(learnable=True, iterations=2)
        again.load_state_dict(model.state_dict())
        assert again.bias_strength.item() == 0.25


class TestPresets:
    def test_presets(self):
        assert repr(RPCADenoiser.preset("paper")) == repr(RPCADenoiser())
        auto = RPCADenoiser.preset("auto")
        assert auto.k == "auto" and auto.iterations == "auto" and auto.bias_correction is True
        assert RPCADenoiser.preset("auto", k=24).k == 24
        with pytest.raises(ValueError, match="preset must be one of"):
            RPCADenoiser.preset("best")
