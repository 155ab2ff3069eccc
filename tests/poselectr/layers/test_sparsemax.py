import numpy as np
import pytest
import torch

from poselectr.layers import sparsemax
from poselectr.layers.attention import SpatialSelfAttention
from poselectr.layers.sparsemax import fixed_point_steps, sparsemax_fixed_point


def simplex_projection(v: np.ndarray) -> np.ndarray:
    """Brute force: try every support size, keep the one consistent with the KKT conditions."""
    n = len(v)
    order = np.argsort(-v)
    for k in range(n, 0, -1):
        tau = (v[order[:k]].sum() - 1.0) / k
        p = np.maximum(v - tau, 0.0)
        if (p > 0).sum() == k and abs(p.sum() - 1.0) < 1e-9:
            return p
    raise AssertionError("no support size satisfied the KKT conditions")


def test_sparsemax_is_a_distribution_with_exact_zeros():
    x = torch.randn(64, 17) * 3
    p = sparsemax(x, dim=-1)
    assert torch.all(p >= 0)
    torch.testing.assert_close(p.sum(-1), torch.ones(64))
    assert (p == 0).sum() > 0


def test_sparsemax_matches_brute_force_projection_float64():
    rng = np.random.default_rng(0)
    for _ in range(50):
        v = rng.normal(size=rng.integers(2, 30)) * rng.uniform(0.1, 5)
        got = sparsemax(torch.from_numpy(v)).numpy()
        np.testing.assert_allclose(got, simplex_projection(v), atol=1e-12)


def test_sparsemax_other_dim_and_large_gap():
    x = torch.randn(3, 5, 4, dtype=torch.float64)
    torch.testing.assert_close(sparsemax(x, dim=1), sparsemax(x.transpose(1, 2), -1).transpose(1, 2))
    one_hot = sparsemax(torch.tensor([10.0, 0.0, -1.0]))
    assert one_hot.tolist() == [1.0, 0.0, 0.0]


def test_sparsemax_gradcheck():
    x = torch.randn(4, 7, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sparsemax, (x,))


def test_sparsemax_inside_attention_rows_sum_to_one():
    attn = SpatialSelfAttention(dim=32, heads=4, normalizer="sparsemax")
    a = attn.attention_map(torch.randn(2, 16, 32) * 4)
    assert a.shape == (2, 4, 16, 16)
    torch.testing.assert_close(a.sum(-1), torch.ones(2, 4, 16))
    assert (a == 0).any()


def test_unknown_normalizer_is_named():
    with pytest.raises(ValueError, match="sparsemax"):
        SpatialSelfAttention(dim=8, heads=2, normalizer="entmax")


@pytest.mark.parametrize("scale", [0.05, 1.0, 4.0, 30.0])
def test_fixed_point_is_exact_once_it_has_the_steps_it_needs(scale):
    x = torch.randn(200, 64, dtype=torch.float64) * scale
    steps = fixed_point_steps(x)
    assert 1 <= steps <= 64
    torch.testing.assert_close(sparsemax_fixed_point(x, -1, steps), sparsemax(x), atol=1e-10, rtol=0)
    torch.testing.assert_close(sparsemax_fixed_point(x, -1, steps + 3), sparsemax(x), atol=1e-10,
                               rtol=0)
    if steps > 1:  # and it is the fewest: one step less is not exact on some row
        short = sparsemax_fixed_point(x, -1, steps - 1)
        assert (short - sparsemax(x)).abs().max() > 1e-9


def test_fixed_point_with_too_few_steps_keeps_extra_mass_never_less():
    x = torch.randn(500, 64, dtype=torch.float64) * 2
    steps = fixed_point_steps(x)
    assert steps >= 2  # 500 random rows always need more than one step
    short = sparsemax_fixed_point(x, -1, 1)
    assert torch.all(short.sum(-1) >= 1 - 1e-12)
    assert (short.sum(-1) > 1 + 1e-6).any()  # not exact yet: tau still below the true one
    assert torch.all((short > 0) >= (sparsemax(x) > 0))  # support only shrinks towards exact


def test_fixed_point_other_dim_low_precision_and_bad_steps():
    x = torch.randn(3, 9, 5)
    torch.testing.assert_close(sparsemax_fixed_point(x, 1, 9), sparsemax(x, 1), atol=1e-6, rtol=0)
    y = sparsemax_fixed_point(x.bfloat16(), -1, 5)
    assert y.dtype == torch.bfloat16
    with pytest.raises(ValueError, match="steps >= 1"):
        sparsemax_fixed_point(x, -1, 0)


def test_attention_uses_the_fixed_point_only_when_told():
    attn = SpatialSelfAttention(dim=32, heads=4, normalizer="sparsemax")
    x = torch.randn(2, 16, 32) * 4
    exact = attn.attention_map(x)
    attn.fixed_point_steps = 1
    assert not torch.allclose(attn.attention_map(x), exact)  # one step is not enough here
    attn.fixed_point_steps = fixed_point_steps(attn.scores(x))
    torch.testing.assert_close(attn.attention_map(x), exact, atol=1e-6, rtol=0)
