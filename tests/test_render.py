import numpy as np
import pytest
from helpers import require_module

from rpca_torch.render import before_after, draw_cloud, even_sample, is_blank, view_matrix


@pytest.fixture(autouse=True)
def _matplotlib():
    require_module("matplotlib")  # the viz extra: make test installs it, so CI fails without it


def test_view_matrix_is_a_rotation_whose_third_row_points_at_the_camera():
    for elevation, azimuth in ((0.0, 0.0), (30.0, 45.0), (-60.0, 200.0), (90.0, 10.0)):
        r = view_matrix(elevation, azimuth)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(view_matrix(0.0, 0.0)[2], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(view_matrix(90.0, 0.0)[2], [0.0, 0.0, 1.0], atol=1e-12)


def test_the_nearest_points_are_drawn_last():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = np.array([[5.0, 0, 0], [-5.0, 0, 0], [0.0, 0, 0]])  # camera on +x: the first is nearest
    fig, ax = plt.subplots()
    drawn = draw_cloud(ax, points, np.array([2.0, 0.0, 1.0]), (0.0, 2.0), view=(0.0, 0.0), extent=1.0)
    np.testing.assert_array_equal(drawn.get_array(), [0.0, 1.0, 2.0])  # far to near
    plt.close(fig)


def test_even_sample_keeps_small_clouds_and_spreads_large_ones():
    np.testing.assert_array_equal(even_sample(5, 10), np.arange(5))
    picked = even_sample(1000, 10)
    assert len(picked) == 10 and picked[0] == 0 and picked[-1] == 999 and np.all(np.diff(picked) > 0)


def test_before_after_writes_a_picture_that_is_not_blank(tmp_path):
    rng = np.random.default_rng(0)
    before = rng.standard_normal((2000, 3))
    after = before / np.linalg.norm(before, axis=1, keepdims=True)
    before_after(tmp_path / "p.png", before, after, "a test")
    assert (tmp_path / "p.png").stat().st_size > 0 and not is_blank(tmp_path / "p.png")


def test_is_blank_tells_an_empty_picture(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    fig.savefig(tmp_path / "empty.png")
    plt.close(fig)
    assert is_blank(tmp_path / "empty.png")
