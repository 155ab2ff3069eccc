"""The pose head's node-grid resampling, which lets a model grow to a larger input (--init)."""

import pytest
import torch

from poselectr.models.head import resample_node_weights


@pytest.mark.parametrize("old,new", [(4, 5), (4, 6), (5, 4), (4, 8)])
def test_a_feature_constant_over_the_grid_keeps_its_pre_activation(old, new):
    torch.manual_seed(0)
    hidden, dim = 7, 3
    w = torch.randn(hidden, old * old * dim, dtype=torch.float64)
    v = torch.randn(dim, dtype=torch.float64)
    grown = resample_node_weights(w, old, new)
    assert grown.shape == (hidden, new * new * dim)
    torch.testing.assert_close(grown @ v.repeat(new * new), w @ v.repeat(old * old))


def test_a_weight_stays_where_on_the_crop_it_was():
    dim = 2
    w = torch.zeros(1, 4, 4, dim)
    w[0, 0, 3, 1] = 1.0  # top-right node, channel 1
    grown = resample_node_weights(w.reshape(1, -1), 4, 5).reshape(5, 5, dim)
    # old column 3 is [3, 4) of 4; new cells are 0.8 wide: columns 3 ([2.4, 3.2)) and 4 ([3.2, 4))
    nonzero = {tuple(i) for i in grown.nonzero().tolist()}
    assert nonzero == {(0, 3, 1), (0, 4, 1), (1, 3, 1), (1, 4, 1)}
    assert grown[0, 4, 1] == pytest.approx(0.8 * 0.8)  # the share of the old cell under it
    assert grown[1, 3, 1] == pytest.approx(0.2 * 0.2)


def test_the_same_grid_is_the_identity_and_a_bad_width_is_refused():
    w = torch.randn(3, 16 * 5)
    torch.testing.assert_close(resample_node_weights(w, 4, 4), w)
    with pytest.raises(ValueError, match="4x4 nodes"):
        resample_node_weights(torch.randn(3, 17), 4, 5)
