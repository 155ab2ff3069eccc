import numpy as np
import pytest
import torch

from poselectr.layers import sparsemax
from poselectr.layers.attention import SpatialSelfAttention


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
