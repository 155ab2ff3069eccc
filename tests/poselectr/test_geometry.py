"""The torch projection onto SO(3): the runtime's rotation, and a gradient that stays finite
where a trained network's outputs sit (nearly orthogonal matrices)."""

import numpy as np
import torch

from poselectr.geometry import project_to_so3
from runtime.geometry import project_to_so3 as np_project_to_so3


def _rotations(n: int, seed: int = 0) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    return q * torch.linalg.det(q)[:, None, None]  # det +1


def test_projection_equals_the_runtime_one_also_for_reflections():
    m = torch.randn(16, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    # det < 0 with distinct singular values: the nearest rotation is unique and not U V^T
    m[:4] = -_rotations(4) @ torch.diag(torch.tensor([3.0, 2.0, 1.0], dtype=torch.float64))
    R = project_to_so3(m)
    np.testing.assert_allclose(R.numpy(), np_project_to_so3(m.numpy()), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(16, dtype=torch.float64))


def test_gradient_matches_finite_differences():
    m = torch.randn(6, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    m[0] *= -1
    assert torch.autograd.gradcheck(project_to_so3, (m.requires_grad_(),))


def test_gradient_is_finite_at_exact_rotations():
    """Where autograd through torch.linalg.svd gives NaN (equal singular values), ours is the
    tangent projection of the incoming gradient: R skew(R^T G)."""
    R = _rotations(5, seed=3).float()
    g = torch.randn(5, 3, 3, generator=torch.Generator().manual_seed(4))
    m = R.clone().requires_grad_()
    (project_to_so3(m) * g).sum().backward()
    # at M = R (P = I) the formula reduces to R (R^T G - G^T R) / 2
    rtg = R.transpose(1, 2) @ g
    expected = R @ (rtg - rtg.transpose(1, 2)) / 2
    assert torch.isfinite(m.grad).all()
    torch.testing.assert_close(m.grad, expected, atol=1e-5, rtol=1e-5)
    svd_route = R.clone().requires_grad_()
    u, _, vh = torch.linalg.svd(svd_route)
    ((u @ vh) * g).sum().backward()
    assert not torch.isfinite(svd_route.grad).all()  # why the custom backward exists


def test_projection_of_any_matrix_matches_numpy_and_is_a_rotation():
    m = np.random.default_rng(1).normal(size=(16, 9))
    R = project_to_so3(torch.from_numpy(m)).numpy()
    np.testing.assert_allclose(R, np_project_to_so3(m), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
