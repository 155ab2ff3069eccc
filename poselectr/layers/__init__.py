"""Layers, one idea per file. Re-exports the names other stages rely on."""

from poselectr.layers.attention import AttentionBlock, SpatialSelfAttention
from poselectr.layers.distill import DistillingLayer
from poselectr.layers.graph import grid_adjacency, grid_laplacian, normalized_laplacian
from poselectr.layers.graph_conv import PolynomialGraphConv
from poselectr.layers.polynomial import chebyshev_basis, legendre_basis, rescale_laplacian
from poselectr.layers.sparsemax import Sparsemax, sparsemax

__all__ = [
    "AttentionBlock", "SpatialSelfAttention", "DistillingLayer", "grid_adjacency",
    "grid_laplacian", "normalized_laplacian", "PolynomialGraphConv", "chebyshev_basis",
    "legendre_basis", "rescale_laplacian", "Sparsemax", "sparsemax",
]
