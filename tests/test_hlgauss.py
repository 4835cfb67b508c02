import math

import pytest
import torch

from deas_vla import DeasError, HLGauss


def test_probs_sum_to_one_and_round_trip_inside_support():
    hl = HLGauss(-10.0, 5.0, num_bins=101, sigma_ratio=0.75)
    y = torch.linspace(-9.0, 4.0, 257)
    p = hl.to_probs(y)
    assert p.shape == (257, 101)
    assert torch.allclose(p.sum(-1), torch.ones(257), atol=1e-5)
    assert (p >= 0).all()
    back = hl.to_value(torch.log(p))
    assert torch.allclose(back, y, atol=1e-3)


def test_sigma_is_ratio_of_bin_width_and_matches_normal_cdf():
    hl = HLGauss(0.0, 1.0, num_bins=10, sigma_ratio=0.75)
    assert hl.sigma == pytest.approx(0.075)
    y = torch.tensor([0.33])
    p = hl.to_probs(y)[0].double()
    normal = torch.distributions.Normal(0.33, 0.075)
    edges = torch.linspace(0, 1, 11, dtype=torch.float64)
    mass = normal.cdf(edges[1:]) - normal.cdf(edges[:-1])
    assert torch.allclose(p, mass / mass.sum(), atol=1e-6)


def test_edges_are_biased_inward_but_stay_in_support_and_clamp_outside():
    hl = HLGauss(-1.0, 1.0, num_bins=51)
    v = hl.to_value(torch.log(hl.to_probs(torch.tensor([-1.0, 1.0, -7.0, 9.0]))))
    assert (v > -1).all() and (v < 1).all()
    # a target at the edge loses half its Gaussian: the read-back moves inward by < 1 bin
    bin_width = 2.0 / 51
    assert v[0] + 1 < bin_width and 1 - v[1] < bin_width
    # targets beyond the support clamp to the edge
    assert v[2] == pytest.approx(v[0].item()) and v[3] == pytest.approx(v[1].item())


def test_to_value_of_logits_is_expectation_over_centres():
    hl = HLGauss(0.0, 4.0, num_bins=4)
    logits = torch.log(torch.tensor([[0.1, 0.2, 0.3, 0.4]]))
    assert hl.to_value(logits).item() == pytest.approx(
        0.1 * 0.5 + 0.2 * 1.5 + 0.3 * 2.5 + 0.4 * 3.5, rel=1e-5
    )


@pytest.mark.parametrize(
    "args", [(1.0, 1.0), (2.0, 1.0), (0.0, math.inf), (0.0, 1.0, 1), (0.0, 1.0, 10, 0.0)]
)
def test_bad_support_is_rejected(args):
    with pytest.raises(DeasError):
        HLGauss(*args)
