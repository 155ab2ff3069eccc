import numpy as np
import pytest
import torch
from numpy.polynomial import chebyshev as C
from numpy.polynomial import legendre as L

from poselectr.layers import PolynomialGraphConv, chebyshev_basis, grid_laplacian, legendre_basis
from poselectr.layers.graph import grid_adjacency


def test_grid_adjacency_is_four_neighbour_row_major():
    a = grid_adjacency(3, 4)
    assert a.shape == (12, 12) and np.allclose(a, a.T)
    assert a[0, 1] == 1 and a[0, 4] == 1 and a[0, 5] == 0 and a[3, 4] == 0
    assert sorted(set(a.sum(1).astype(int))) == [2, 3, 4]


@pytest.mark.parametrize("h,w", [(2, 2), (4, 4), (3, 5), (8, 8)])
def test_rescaled_spectrum_in_unit_interval(h, w):
    lam = np.linalg.eigvalsh(grid_laplacian(h, w))
    assert lam.min() > -1e-12 and abs(lam.max() - 2.0) < 1e-9
    lam_rescaled = lam - 1.0
    assert lam_rescaled.min() >= -1 - 1e-12 and lam_rescaled.max() <= 1 + 1e-12


@pytest.mark.parametrize("basis,family", [(legendre_basis, L), (chebyshev_basis, C)])
def test_basis_equals_eigendecomposition(basis, family):
    lap = grid_laplacian(4, 5)
    lam, u = np.linalg.eigh(lap)
    polys = basis(lap, 5)
    assert polys.shape == (6, 20, 20)
    for k in range(6):
        coef = np.zeros(k + 1)
        coef[k] = 1
        expected = u @ np.diag(_val(family, lam - 1, coef)) @ u.T
        np.testing.assert_allclose(polys[k], expected, atol=1e-10)


def _val(family, x, coef):
    return family.legval(x, coef) if family is L else family.chebval(x, coef)


def test_torch_and_numpy_bases_agree():
    lap = grid_laplacian(3, 3)
    t = legendre_basis(grid_laplacian(3, 3, like=torch.zeros(1)), 4)
    np.testing.assert_allclose(t.numpy(), legendre_basis(lap, 4), atol=1e-12)


def test_legendre_and_chebyshev_differ_from_order_two():
    lap = grid_laplacian(4, 4)
    leg, cheb = legendre_basis(lap, 3), chebyshev_basis(lap, 3)
    np.testing.assert_allclose(leg[:2], cheb[:2])
    assert not np.allclose(leg[2], cheb[2])


def test_graph_conv_buffers_are_the_basis_and_propagate_along_the_grid():
    conv = PolynomialGraphConv(dim=8, grid=(4, 4), order=2, basis="legendre")
    np.testing.assert_allclose(
        conv.polynomials.reshape(3, 16, 16).numpy(), legendre_basis(grid_laplacian(4, 4), 2),
        atol=1e-6,
    )
    # A feature at one node reaches its 2-hop neighbourhood (order 2) and nothing farther.
    x = torch.zeros(1, 16, 8)
    x[0, 0, 0] = 1.0
    with torch.no_grad():
        torch.manual_seed(0)
        conv.proj.weight.normal_()
        conv.proj.bias.zero_()
        y = conv(x) - x
    changed = (y.abs().sum(-1) > 1e-6)[0].reshape(4, 4)
    assert changed[0, 0] and changed[0, 2] and changed[1, 1]
    assert not changed[3, 3] and not changed[0, 3]


def test_graph_conv_rejects_wrong_node_count():
    conv = PolynomialGraphConv(dim=8, grid=(2, 2), order=1)
    with pytest.raises(ValueError, match="4 nodes"):
        conv(torch.zeros(1, 5, 8))
