"""RPCANet (rpca_torch.net): the learned correction on top of the robust frame, and its shipped weights."""

from __future__ import annotations

import math
from importlib.resources import files

import pytest
import torch
from helpers import data_path, noisy_sphere, thin_plate

from rpca_torch import RPCADenoiser, RPCANet, knn, knn_points, rpca_denoise
from rpca_torch.batching import compute_dtype
from rpca_torch.data import load_points
from rpca_torch.net import NET_ITERATIONS, NET_K, NET_K_CANDIDATES, WEIGHTS_FILE
from rpca_torch.selection import noise_sigma


@pytest.fixture(scope="module")
def pretrained():
    return RPCANet.pretrained()


def tangent_plane_error(clean: torch.Tensor, normals: torch.Tensor, points: torch.Tensor) -> float:
    """Mean squared distance of points (N, 3) to the tangent planes of their nearest clean points (M, 3).

    normals: (M, 3) unit normals of the clean points.
    """
    nearest = knn_points(points.double()[None], clean[None], K=1).idx[0, :, 0]
    return float(((points.double() - clean[nearest]) * normals[nearest]).sum(-1).square().mean())


def radial_error(points: torch.Tensor) -> float:
    return float((points.detach().norm(dim=-1) - 1).square().mean())


def rotation(generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    return q * torch.sign(torch.diagonal(r))


def test_untrained_net_is_the_papers_pass(generator):
    """Zero last layers give equal shares and no signed part: the paper's pass (shift and shrink on), unbiased."""
    x = noisy_sphere(3000, generator, 0.01)
    net = RPCANet(k=24, iterations=2, max_dilation=1).double()
    expected = rpca_denoise(x, 24, bias_correction=False, iterations=2).points
    torch.testing.assert_close(net(x), expected, atol=1e-9, rtol=0)


def test_shapes_layouts_and_small_clouds(generator, device):
    """Padded with lengths and packed with batch equal each cloud alone, each at the size k="auto" chose
    for it (two sizes here); clouds under 3 points pass through."""
    net = RPCANet.pretrained().to(device)
    clouds = [noisy_sphere(n, generator, sigma).float().to(device) for n, sigma in ((700, 0.002), (400, 0.08), (2, 0))]
    alone = [net(c) for c in clouds]
    assert torch.equal(alone[2], clouds[2])
    padded = torch.zeros(3, 700, 3, device=device)
    for b, c in enumerate(clouds):
        padded[b, : len(c)] = c
    lengths = torch.tensor([len(c) for c in clouds], device=device)
    sizes = net._chosen_sizes(padded, lengths)
    assert sizes[0] != sizes[1] and set(sizes.tolist()) <= set(NET_K_CANDIDATES)
    out = net(padded, lengths=lengths)
    packed = net(torch.cat(clouds), batch=torch.repeat_interleave(torch.arange(3, device=device), lengths))
    for b, c in enumerate(clouds):
        torch.testing.assert_close(out[b, : len(c)], alone[b], atol=1e-5, rtol=0)
    assert torch.equal(out[1, 400:], padded[1, 400:]) and torch.equal(out[2, 2:], padded[2, 2:])  # padding kept
    torch.testing.assert_close(packed, torch.cat(alone), atol=1e-5, rtol=0)
    assert out.shape == padded.shape and out.dtype == padded.dtype and out.device == padded.device


def test_equivariant_to_rotation_translation_scale_and_noncontiguous(generator):
    """Its inputs are invariants of the frame, so moving the cloud moves the output the same way (at a
    given k; k="auto" draws fixed noise for its choice, which a rotation does not turn with the cloud)."""
    x = noisy_sphere(2000, generator, 0.02)
    net = RPCANet.pretrained(k=NET_K).double()
    r, shift, scale = rotation(generator), torch.tensor([3.0, -1.0, 0.5], dtype=torch.float64), 7.5
    moved = net((x @ r.T * scale + shift).T.contiguous().T)  # a non-contiguous view
    torch.testing.assert_close(moved, net(x) @ r.T * scale + shift, atol=1e-7 * scale, rtol=0)


def test_gradients_through_the_frame_the_eigen_solve_and_the_networks(generator):
    """gradcheck of one pass in the points (float64), neighbourhoods and sigma held, as forward holds them;
    every parameter of the trained net gets a finite gradient through a whole forward."""
    x = noisy_sphere(60, generator, 0.05)
    net = RPCANet.pretrained().double()
    neighbours = knn(x, 10)
    rows, sigma = torch.arange(60), torch.full((60,), 0.05, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda table: net._step(table, neighbours, rows, sigma)[0], (x.requires_grad_(True),), eps=1e-6, atol=1e-5
    )
    net(x).square().sum().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert all(float(g.abs().max()) > 0 for g in grads)


def test_returns_unit_normals_with_the_same_points(pretrained, generator):
    x = noisy_sphere(1500, generator, 0.01).float()
    result = RPCANet.pretrained(return_normals=True)(x)
    assert torch.equal(result.points, pretrained(x))
    torch.testing.assert_close(result.normals.norm(dim=-1), torch.ones(1500), atol=1e-5, rtol=0)
    radial = torch.nn.functional.normalize(result.points, dim=-1)
    assert float((result.normals * radial).sum(-1).abs().mean()) > 0.99  # a sphere's normals are radial
    empty = RPCANet(return_normals=True)(torch.zeros(0, 3))
    assert empty.points.shape == empty.normals.shape == (0, 3)


def test_compiled_equals_eager(pretrained, generator):
    """torch.compile traces the networks and breaks its graph at the searches and around k="auto"'s
    choice, which runs eagerly (about 40 s of compiling here)."""
    x = noisy_sphere(1000, generator, 0.01).float()
    with torch.no_grad():
        torch.testing.assert_close(torch.compile(pretrained)(x), pretrained(x), atol=1e-5, rtol=0)


def test_deterministic(pretrained, generator):
    x = noisy_sphere(3000, generator, 0.02).float()
    assert torch.equal(pretrained(x), pretrained(x))


def test_follows_the_input_dtype(pretrained, generator):
    x = noisy_sphere(500, generator, 0.02)
    for dtype in (torch.float32, torch.float64, torch.bfloat16):
        assert pretrained(x.to(dtype)).dtype == dtype


def test_refuses_what_it_cannot_denoise(pretrained):
    with pytest.raises(ValueError, match="3-D points"):
        pretrained(torch.rand(100, 2))
    with pytest.raises(ValueError, match="k must be an integer >= 3"):
        RPCANet(k=2)
    with pytest.raises(ValueError, match="k must be one of 'auto'"):
        RPCANet(k="adaptive")
    with pytest.raises(ValueError, match="iterations must be an integer >= 1"):
        RPCANet(iterations=0)
    with pytest.raises(ValueError, match="NaN or Inf"):
        pretrained(torch.tensor([[0.0, 0.0, 0.0], [1.0, math.nan, 0.0], [0.0, 1.0, 0.0]]))
    assert pretrained(torch.zeros(0, 3)).shape == (0, 3)


def test_shipped_weights_are_small_and_load_by_the_preset(pretrained, generator):
    """Under 1 MB, at most 100,000 parameters, the training's record beside them; preset('learned') is the same net."""
    weights = files("rpca_torch").joinpath(WEIGHTS_FILE)
    assert len(weights.read_bytes()) < 1 << 20
    assert files("rpca_torch").joinpath(WEIGHTS_FILE.replace(".pt", ".json")).is_file()
    assert sum(p.numel() for p in pretrained.parameters()) <= 100_000
    assert not pretrained.training
    x = noisy_sphere(800, generator, 0.02).float()
    learned = RPCADenoiser.preset("learned")
    assert isinstance(learned, RPCANet) and torch.equal(learned(x), pretrained(x))
    with pytest.raises(ValueError, match="takes no overrides but noise"):
        RPCADenoiser.preset("learned", k=8)


def test_training_lowered_the_error_of_a_noisy_sphere(pretrained, generator):
    """A shape it never saw: below the noisy input, the paper's defaults and the untrained net alike."""
    x = noisy_sphere(10_000, generator, 0.02).float()
    untrained = RPCANet()
    trained = radial_error(pretrained(x))
    assert trained < 0.5 * radial_error(rpca_denoise(x, 16).points)
    assert trained < 0.5 * radial_error(untrained(x))
    assert trained < 0.1 * radial_error(x)


def test_on_a_held_out_cad_mesh_it_beats_the_papers_defaults(pretrained):
    """fandisk (sharp edges; not a training mesh), 10K Poisson-disk points at 2 % noise, P2M to the mesh."""
    from rpca_torch.data.mesh import load_mesh, normalise_mesh, sample_mesh
    from rpca_torch.metrics import point_to_mesh_distance

    mesh = normalise_mesh(load_mesh(data_path("meshes", "fandisk.obj")))
    clean, _ = sample_mesh(mesh, 10_000, method="poisson", seed=3)
    noisy = (
        clean + 0.02 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(4), dtype=clean.dtype)
    ).float()

    def p2m(points):
        return float(point_to_mesh_distance(points.double(), mesh.vertices, mesh.faces).total)

    assert p2m(pretrained(noisy)) < 0.7 * p2m(rpca_denoise(noisy, 16).points)


def test_auto_size_keeps_thin_parts_where_the_trained_size_flattens_them(pretrained):
    """PU-Net's casting (5K points, thin walls; no training shape) at 1 % noise: k="auto" picks a smaller
    size, whose tangent-plane error to the clean cloud is below 0.6x the trained k = 48's (0.46-0.48x
    for three draws of the noise)."""
    clean, normals = load_points(data_path("punet_mc5k", "casting.xyz"))
    centre = (clean.amax(0) + clean.amin(0)) / 2
    clean, normals = (
        (clean - centre) / (clean - centre).norm(dim=-1).max(),
        normals / normals.norm(dim=-1, keepdim=True),
    )
    noisy = (
        clean + 0.01 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(5), dtype=clean.dtype)
    ).float()

    fixed = RPCANet.pretrained(k=NET_K)
    with torch.no_grad():
        chosen = int(pretrained._chosen_sizes(noisy[None], torch.tensor([len(noisy)]))[0])
        auto_error, fixed_error = (tangent_plane_error(clean, normals, net(noisy)) for net in (pretrained, fixed))
    assert chosen < NET_K
    assert auto_error < 0.6 * fixed_error


def test_decisions_are_logged_per_cloud(pretrained, generator, caplog):
    """As the filter's: one CloudDecision per filtered cloud (the chosen size, the passes, the noise in x's units)."""
    x = torch.stack([noisy_sphere(300, generator, sigma).float() for sigma in (0.002, 0.05)] + [torch.zeros(300, 3)])
    lengths = torch.tensor([300, 300, 2])  # the last cloud passes through: no record
    with caplog.at_level("INFO", logger="rpca_torch"):
        pretrained(x, lengths)
        RPCANet.pretrained(k=NET_K)(x, lengths)
        pretrained(10.0 * x, lengths)
    sizes = pretrained._chosen_sizes(x, lengths).tolist()
    decisions = [r.decision for r in caplog.records]
    assert [(d.cloud, d.num_clouds, d.k, d.passes, d.bias_correction) for d in decisions] == [
        (0, 3, sizes[0], NET_ITERATIONS, False),
        (1, 3, sizes[1], NET_ITERATIONS, False),
        (0, 3, None, NET_ITERATIONS, False),
        (1, 3, None, NET_ITERATIONS, False),
        (0, 3, sizes[0], NET_ITERATIONS, False),
        (1, 3, sizes[1], NET_ITERATIONS, False),
    ]
    assert [r.getMessage() for r in caplog.records] == [d.describe() for d in decisions]
    assert 0.5 < decisions[1].noise / 0.05 < 1.5
    for unit, scaled in zip(decisions[:2], decisions[4:], strict=True):
        assert scaled.noise == pytest.approx(10.0 * unit.noise, rel=1e-4)  # in the input's units


class TestKnownNoise:
    """noise=: the size choice scores its trials with a sigma the user knows, as the filter's k="auto" does."""

    def test_the_estimate_given_changes_nothing(self, pretrained, generator):
        x = noisy_sphere(3000, generator, 0.02).float()
        estimate = float(noise_sigma(x.to(compute_dtype(x.dtype))))  # the whole cloud is its own crop
        with torch.no_grad():
            assert torch.equal(pretrained(x), RPCANet.pretrained(noise=estimate)(x))

    def test_a_thin_plate_given_its_noise_is_flattened_less(self, pretrained):
        """Two sheets 3 sigma apart, whose estimate reads them as one noisier sheet (measured over four
        draws: 0.64-0.67x the error with the estimate)."""
        x, error = thin_plate(sigma=0.01)
        with torch.no_grad():
            estimated, given = error(pretrained(x)), error(RPCANet.pretrained(noise=0.01)(x))
        assert given < 0.75 * estimated, (given, estimated)

    def test_one_per_cloud_of_a_batch_and_the_preset_takes_it(self, generator):
        clouds = [noisy_sphere(1500, generator, 0.01).float(), 3.0 * noisy_sphere(1000, generator, 0.03).float()]
        noise = (0.01, 0.09)
        padded, lengths = torch.nn.utils.rnn.pad_sequence(clouds, batch_first=True), torch.tensor([1500, 1000])
        with torch.no_grad():
            batch = RPCANet.pretrained(noise=noise)(padded, lengths)
            for cloud, sigma, out, n in zip(clouds, noise, batch, lengths, strict=True):
                torch.testing.assert_close(out[:n], RPCANet.pretrained(noise=sigma)(cloud))
            assert torch.equal(RPCANet.pretrained(noise=torch.tensor(noise))(padded, lengths), batch)
            assert torch.equal(RPCADenoiser.preset("learned", noise=noise)(padded, lengths), batch)
            with pytest.raises(ValueError, match="3 sigmas for a batch of 2 clouds"):
                RPCANet.pretrained(noise=(0.01, 0.02, 0.03))(padded, lengths)

    def test_it_is_what_the_log_reports(self, generator, caplog):
        with caplog.at_level("INFO", logger="rpca_torch"), torch.no_grad():
            RPCANet.pretrained(noise=0.0123)(noisy_sphere(800, generator, 0.01).float())
        assert [r.decision.noise for r in caplog.records] == [pytest.approx(0.0123)]

    @pytest.mark.parametrize(
        "options, error, match",
        [
            ({"k": NET_K, "noise": 0.01}, ValueError, f"needs k='auto', got k={NET_K}"),
            ({"noise": 0.0}, ValueError, "> 0"),
            ({"noise": True}, TypeError, "a number"),
        ],
    )
    def test_bad_noise(self, options, error, match):
        with pytest.raises(error, match=match):
            RPCANet(**options)
