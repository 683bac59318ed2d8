"""The paper's claims, redone (rpca_torch/paper.py): direction and a sound margin, not exact figures."""

import pytest

from rpca_torch.paper import cube_experiment, outlier_experiment, parabola_experiment


def test_figure1_robust_weights_resist_outliers():
    """Three outliers tilt plain PCA's line by 35 degrees on average; the robust weights by 19."""
    errors = outlier_experiment(seeds=100)
    assert errors["inverse"] < 0.75 * errors["uniform"], errors


@pytest.mark.parametrize("k", [30, 45])
def test_figure3_shrinkage_prevention_cuts_the_area_error(k):
    """Paper: 34 % -> 10 %. Measured: 38 % -> 1.9 % (k = 30), 54 % -> 3.7 % (k = 45)."""
    res = parabola_experiment(k=k, seeds=10)
    assert res["area_error_with_shrink"] * 3 < res["area_error_without_shrink"], res
    assert res["area_error_without_shrink"] > 0.2, res  # the setup does shrink the curve


def test_figure4_bias_correction_where_the_first_pass_is_biased():
    """Paper: distance to the curve reduced by 57 %. Measured 55 % at k = 45 (neighbourhoods of
    a quarter of the curve, where the first pass's bias dominates)."""
    res = parabola_experiment(k=45, seeds=10)
    assert res["bias_correction_distance_reduction"] > 0.3, res


def test_bias_correction_costs_accuracy_where_the_first_pass_is_unbiased():
    """The limit the paper does not state: with small neighbourhoods (k = 20 of 200) the
    correction 2 P1 - P2 adds back noise (+22 % distance measured)."""
    res = parabola_experiment(k=20, seeds=10)
    assert res["distance_with_bias_correction"] > res["distance_without_bias_correction"], res


def test_figure5_edges_no_worse_than_plain_pca():
    """The paper shows sharp cube edges kept by the robust fit and the shift. We measure no
    advantage over plain PCA near edges (distance and normal error within a few per cent either
    way, docs/paper.md); the defaults must at least not be worse by more than 10 %."""
    res = cube_experiment(n=10_000, k=16, seeds=1)
    ours, plain = res["paper defaults"], res["plain PCA (uniform, no shift)"]
    assert ours["distance_near_edges"] < 1.1 * plain["distance_near_edges"], res
    assert ours["normal_error_near_edges"] < 1.1 * plain["normal_error_near_edges"], res


def test_figure5_edges_kept_by_the_sharp_variant():
    """What the paper shows, delivered by preset("sharp") on the same cube: near the edges it ends
    at most 0.6 times as far from the cube as the defaults and plain PCA (0.51 and 0.52 measured
    at 20K points over 2 seeds, docs/paper.md), and nearer over all points."""
    res = cube_experiment(n=20_000, k=16, seeds=1)
    sharp = res["preset('sharp')"]
    for other in ("paper defaults", "plain PCA (uniform, no shift)"):
        assert sharp["distance_near_edges"] < 0.6 * res[other]["distance_near_edges"], res
        assert sharp["distance"] < res[other]["distance"], res
