"""Both losses: each term answers to its own error, and the point-matching loss forgives exactly
the object's symmetries."""

import numpy as np
import pytest
import torch

from poselectr.geometry import decode_translation_torch
from poselectr.losses import point_matching_loss, pose_loss
from poselectr.symmetry import axis_angle_matrix, symmetry_transforms
from runtime.geometry import decode_translation, encode_translation

K = torch.tensor([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _target(R, t, box):
    code = encode_translation(t.numpy(), K.numpy(), box.numpy(), "site")
    return torch.cat([R.reshape(9), torch.tensor(code)]).float()


def test_paper_loss_terms():
    R, t, box = torch.eye(3, dtype=torch.float64), torch.tensor([0.02, -0.01, 0.6]), torch.tensor([340.0, 230.0, 90.0])
    target = _target(R, t.double(), box.double())[None]
    pred = target.clone()
    pred[0, 11] += 0.5  # depth code only
    loss, parts = pose_loss(pred, target, 1.0, 2.0)
    assert parts["loss_rot"] == 0 and parts["loss_trans"] == pytest.approx(0.25)
    assert loss == pytest.approx(0.5)
    pred = target.clone()
    pred[0, 0] -= 1.0  # one rotation entry
    loss, parts = pose_loss(pred, target, 3.0, 1.0)
    assert parts["loss_rot"] == pytest.approx(1.0) and loss == pytest.approx(3.0)


def _pm(symmetric: bool):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, size=(500, 3))
    sym = symmetry_transforms([(np.array([0, 0, 1.0]), np.zeros(3))], []) if symmetric else \
        (np.eye(3)[None], np.zeros((1, 3)))
    return point_matching_loss({1: pts}, {1: sym}, {1: 0.1}, [1], "site", n_points=256)


@pytest.mark.parametrize("symmetric", [False, True])
def test_pm_loss_forgives_only_the_symmetry(symmetric):
    loss_fn = _pm(symmetric)
    R = torch.tensor(axis_angle_matrix([0.3, 0.5, 0.8], 1.1), dtype=torch.float64)
    t = torch.tensor([0.03, 0.01, 0.7], dtype=torch.float64)
    box = torch.tensor([350.0, 250.0, 100.0], dtype=torch.float64)
    spin = torch.tensor(axis_angle_matrix([0, 0, 1.0], 2 * np.pi * 10 / 64))  # a step of the symmetry
    target = _target(R, t, box)[None]
    args = (target, R[None].float(), t[None].float(), torch.zeros(1, dtype=torch.long), K[None].float(),
            box[None].float())
    exact, parts = loss_fn(target, *args)
    assert exact.item() < 1e-4
    spun, parts = loss_fn(_target(R @ spin, t, box)[None], *args)
    if symmetric:
        assert spun.item() < 1e-4
    else:
        assert parts["loss_rot"].item() > 0.05 and parts["loss_trans"].item() < 1e-4


def test_pm_translation_term_is_metric_in_diameters():
    loss_fn = _pm(False)
    R = torch.eye(3, dtype=torch.float64)
    t = torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64)
    box = torch.tensor([325.3, 242.0, 100.0], dtype=torch.float64)
    pred = _target(R, t + torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64), box)[None]  # 2 cm deeper
    _, parts = loss_fn(pred, _target(R, t, box)[None], R[None].float(), t[None].float(),
                       torch.zeros(1, dtype=torch.long), K[None].float(), box[None].float())
    assert parts["loss_trans"].item() == pytest.approx(0.2, rel=1e-3)  # 0.02 m / 0.1 m diameter
    assert parts["loss_rot"].item() < 1e-6


def test_pm_gradient_reaches_the_depth_code():
    loss_fn = _pm(False)
    R, t = torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64)
    box = torch.tensor([325.3, 242.0, 100.0], dtype=torch.float64)
    pred = _target(R, t, box)[None].clone()
    pred[0, 11] += 0.1
    pred.requires_grad_(True)
    loss, _ = loss_fn(pred, _target(R, t, box)[None], R[None].float(), t[None].float(),
                      torch.zeros(1, dtype=torch.long), K[None].float(), box[None].float())
    loss.backward()
    assert pred.grad[0, 11] > 0 and pred.grad[0, :9].abs().max() < 1e-6


def test_torch_decode_matches_runtime_decode():
    rng = np.random.default_rng(1)
    code = rng.normal(size=(5, 3)) * 0.2 + [0, 0, 1.0]
    box = np.c_[rng.uniform(100, 500, 5), rng.uniform(100, 400, 5), rng.uniform(40, 200, 5)]
    Ks = np.repeat(K.numpy()[None], 5, 0)
    ref = decode_translation(code, Ks, box, "site")
    got = decode_translation_torch(torch.tensor(code), torch.tensor(Ks), torch.tensor(box), "site")
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-9)


def test_allocentric_rotation_round_trip_and_what_it_means():
    from runtime.geometry import decode_pose, decode_rotation, encode_rotation, ray_rotation

    rng = np.random.default_rng(2)
    t = np.c_[rng.uniform(-0.3, 0.3, 6), rng.uniform(-0.2, 0.2, 6), rng.uniform(0.4, 1.0, 6)]
    R = np.stack([axis_angle_matrix(rng.normal(size=3), rng.uniform(0, 3)) for _ in range(6)])
    ray = ray_rotation(t)
    np.testing.assert_allclose(ray[..., 2], t / np.linalg.norm(t, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(ray), 1.0, atol=1e-12)
    allo = encode_rotation(R, t, "allocentric")
    np.testing.assert_allclose(decode_rotation(allo, t, "allocentric"), R, atol=1e-12)
    # On the optical axis both encodings agree; off it they differ by the ray's angle.
    on_axis = np.array([0.0, 0.0, 0.7])
    np.testing.assert_allclose(encode_rotation(R[0], on_axis), R[0], atol=1e-12)
    # The same crop appearance (same allocentric rotation) at two places: two egocentric rotations.
    left, right = np.array([-0.2, 0.0, 0.6]), np.array([0.2, 0.0, 0.6])
    a, b = decode_rotation(allo[0], left), decode_rotation(allo[0], right)
    angle = np.degrees(np.arccos((np.trace(a.T @ b) - 1) / 2))
    assert angle == pytest.approx(2 * np.degrees(np.arctan(0.2 / 0.6)), abs=1e-6)
    # decode_pose turns allocentric outputs along the decoded translation's ray.
    Kn = K.numpy()
    box = np.array([[400.0, 260.0, 120.0]])
    code = encode_translation(right, Kn, box[0], "site")
    out = np.concatenate([encode_rotation(R[1], right).ravel(), code])[None]
    R_dec, t_dec = decode_pose(out, Kn, box, "site", "allocentric")
    np.testing.assert_allclose(t_dec[0], right, atol=1e-9)
    np.testing.assert_allclose(R_dec[0], R[1], atol=1e-9)


def _hedge_case(project: bool):
    """One asymmetric box-like object seen along its long axis, four look-alike targets (quarter
    turns about that axis) for the same crop."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.05, 0.05, size=(400, 3)) * [1.0, 0.6, 0.6]
    loss_fn = point_matching_loss({1: pts}, {1: (np.eye(3)[None], np.zeros((1, 3)))}, {1: 0.1}, [1],
                                  "site", project_rotation=project, eta_orthogonal=0.1)
    R1 = torch.tensor(axis_angle_matrix([0.2, 0.9, 0.1], 0.7), dtype=torch.float64)
    targets = [R1 @ torch.tensor(axis_angle_matrix([1.0, 0, 0], k * np.pi / 2)) for k in range(4)]
    t = torch.tensor([0.0, 0.02, 0.6], dtype=torch.float64)
    box = torch.tensor([325.0, 260.0, 110.0], dtype=torch.float64)

    def expected_loss(R_pred):
        pred = _target(R_pred, t, box)[None]
        total = 0.0
        for R in targets:
            loss, parts = loss_fn(pred, _target(R, t, box)[None], R[None].float(), t[None].float(),
                                  torch.zeros(1, dtype=torch.long), K[None].float(), box[None].float())
            total += loss.item() / len(targets)
        return total, parts

    return expected_loss, targets


def test_projected_pm_loss_gives_hedging_nothing():
    """The raw-output pm model learnt to average look-alike poses (its outputs near rank 1, the
    shipped model of Dec 2026); under projection no average beats committing to one of them."""
    raw_loss, targets = _hedge_case(project=False)
    hedge = sum(targets) / 4 + 0.05 * targets[0]  # ~ R1 diag(1, 0, 0): the long axis only
    assert raw_loss(hedge)[0] < 0.9 * raw_loss(targets[0])[0]  # the bug: hedging pays on raw outputs
    proj_loss, targets = _hedge_case(project=True)
    assert proj_loss(hedge)[0] > min(proj_loss(R)[0] for R in targets)


def test_projected_pm_loss_charges_only_the_orthogonality_for_scale():
    loss_fn, targets = _hedge_case(project=True)
    exact, parts = loss_fn(targets[0])
    scaled, parts_scaled = loss_fn(0.5 * targets[0])
    assert parts_scaled["loss_rot"].item() == pytest.approx(parts["loss_rot"].item(), abs=1e-6)
    # ||0.5 R - R||_F^2 = 0.25 * 3
    assert parts_scaled["loss_orth"].item() == pytest.approx(0.75, rel=1e-5)
    assert scaled - exact == pytest.approx(0.1 * 0.75, rel=1e-4)


def test_checkpoints_from_before_the_projection_keep_their_raw_pm_loss():
    from poselectr.config import Config, make_config

    new = make_config("edge", num_objects=3)
    assert new.train.loss.project_rotation and new.train.loss.eta_orthogonal == 0.1
    old = new.to_dict()
    for key in ("project_rotation", "eta_orthogonal"):
        del old["train"]["loss"][key]
    del old["train"]["init"]
    back = Config.from_dict(old)
    assert back.train.loss.kind == "pm" and not back.train.loss.project_rotation
    assert back.train.loss.eta_orthogonal == 0.0 and back.train.init == ""
    assert Config.from_dict(new.to_dict()) == new


def _coordinate_case(symmetric: bool, offset: float = 0.01):
    """A 4x4 grid of model points [m] of one object (diameter 0.1 m), half its cells visible,
    and the loss for it (a continuous symmetry about z through (0, 0, offset), or none)."""
    from poselectr.losses import CoordinateLoss, stack_symmetries

    rng = np.random.default_rng(0)
    coords = torch.tensor(rng.uniform(-0.05, 0.05, size=(1, 3, 4, 4)), dtype=torch.float32)
    visible = torch.zeros(1, 4, 4)
    visible[0, :, :2] = 1.0
    visible[0, 0, 2] = 0.5
    sym = symmetry_transforms([((0, 0, 1), (0, 0, offset))]) if symmetric else symmetry_transforms()
    loss = CoordinateLoss(*stack_symmetries({1: sym}, [1]), torch.tensor([0.1]))
    return coords, visible, loss, sym


def _coord_pred(points_m: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    logit = torch.logit(visible.clamp(0.01, 0.99))
    return torch.cat([points_m / 0.1, logit[:, None]], dim=1)


@pytest.mark.parametrize("symmetric", [True, False])
def test_coordinate_loss_forgives_only_the_symmetry(symmetric):
    coords, visible, loss, _ = _coordinate_case(symmetric)
    idx = torch.zeros(1, dtype=torch.int64)
    _, parts = loss(_coord_pred(coords, visible), coords, visible, idx)
    assert parts["loss_coord"] < 1e-6
    # the points the object shows when turned by 90 deg about its symmetry axis (through its offset)
    S = torch.tensor(axis_angle_matrix(np.array([0, 0, 1.0]), np.pi / 2), dtype=torch.float32)
    s = torch.tensor([0, 0, 0.01]) - S @ torch.tensor([0, 0, 0.01])
    turned = (S.T @ (coords.flatten(2) - s[:, None])).reshape(coords.shape)
    _, parts = loss(_coord_pred(turned, visible), coords, visible, idx)
    if symmetric:
        assert parts["loss_coord"] < 1e-5
    else:
        assert parts["loss_coord"] > 0.1


def test_coordinate_loss_ignores_cells_without_the_object():
    coords, visible, loss, _ = _coordinate_case(False)
    idx = torch.zeros(1, dtype=torch.int64)
    pred = _coord_pred(coords, visible)
    garbage = pred.clone()
    garbage[:, :3, :, 3] += 5.0  # a column with no visible sample
    a = loss(pred, coords, visible, idx)[1]["loss_coord"]
    b = loss(garbage, coords, visible, idx)[1]["loss_coord"]
    assert a == b
    half = pred.clone()
    half[:, 0, 0, 2] += 1.0  # the half-visible cell, one diameter off in x
    c = loss(half, coords, visible, idx)[1]["loss_coord"]
    assert c.item() == pytest.approx(0.5 / visible.sum().item(), rel=1e-4)


def test_coordinate_loss_visibility_term_answers_to_the_mask():
    coords, visible, loss, _ = _coordinate_case(False)
    idx = torch.zeros(1, dtype=torch.int64)
    right = loss(_coord_pred(coords, visible), coords, visible, idx)[1]["loss_visible"]
    wrong = loss(_coord_pred(coords, 1 - visible), coords, visible, idx)[1]["loss_visible"]
    assert wrong > right + 1.0


def _dumbbell_case(eta_chordal: float, symmetric: bool = False):
    """A bar-like object along x (points within 15 mm of the axis, 200 mm long) and a function
    giving the pm loss's parts for a prediction turned by `angle` about `axis` from the truth."""
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-0.1, 0.1, 400), rng.uniform(-0.015, 0.015, (400, 2))]
    sym = symmetry_transforms(discrete=[np.diag([1.0, -1.0, -1.0, 1.0])]) if symmetric \
        else (np.eye(3)[None], np.zeros((1, 3)))
    loss_fn = point_matching_loss({1: pts}, {1: sym}, {1: 0.2}, [1], "site", project_rotation=True,
                                  eta_orthogonal=0.1, eta_chordal=eta_chordal)
    R = torch.tensor(axis_angle_matrix([0.3, -0.5, 0.2], 0.9), dtype=torch.float64)
    t = torch.tensor([0.01, 0.02, 0.7], dtype=torch.float64)
    box = torch.tensor([330.0, 270.0, 150.0], dtype=torch.float64)

    def parts(axis, angle):
        R_pred = R @ torch.tensor(axis_angle_matrix(axis, angle))
        loss, p = loss_fn(_target(R_pred, t, box)[None], _target(R, t, box)[None], R[None].float(),
                          t[None].float(), torch.zeros(1, dtype=torch.long), K[None].float(), box[None].float())
        return loss.item(), {k: v.item() for k, v in p.items()}

    return parts


def test_chordal_term_charges_a_spin_about_the_long_axis_like_any_turn():
    parts = _dumbbell_case(eta_chordal=0.5)
    spin_loss, spin = parts([1.0, 0.0, 0.0], np.radians(60))
    tilt_loss, tilt = parts([0.0, 1.0, 0.0], np.radians(60))
    # the point term barely sees the spin (points within 15 mm of the bar's axis) ...
    assert spin["loss_rot"] < 0.3 * tilt["loss_rot"]
    # ... the chordal term charges both 2 sqrt(2) sin(30 deg), and adds exactly its weight times that
    for p in (spin, tilt):
        assert p["loss_chordal"] == pytest.approx(2 * np.sqrt(2) * np.sin(np.radians(30)), rel=1e-4)
    off_loss, off = _dumbbell_case(eta_chordal=0.0)([1.0, 0.0, 0.0], np.radians(60))
    assert "loss_chordal" not in off
    assert spin_loss - off_loss == pytest.approx(0.5 * spin["loss_chordal"], rel=1e-4)
    assert parts([1.0, 0.0, 0.0], 0.0)[1]["loss_chordal"] < 1e-3


def test_chordal_term_forgives_the_declared_symmetry():
    # a half turn about x is the object's symmetry: the term measures against the symmetric pose
    parts = _dumbbell_case(eta_chordal=0.5, symmetric=True)
    assert parts([1.0, 0.0, 0.0], np.pi)[1]["loss_chordal"] < 1e-3
    assert _dumbbell_case(eta_chordal=0.5)([1.0, 0.0, 0.0], np.pi)[1]["loss_chordal"] == \
        pytest.approx(2 * np.sqrt(2), rel=1e-4)


def test_eta_chordal_reaches_the_loss_config_from_the_cli():
    import argparse

    from poselectr.commands.train import add_arguments, build_config

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = build_config(p.parse_args(["--data", "x", "--eta-chordal", "0.2"]), num_objects=3)
    assert cfg.train.loss.eta_chordal == 0.2
    assert build_config(p.parse_args(["--data", "x"]), num_objects=3).train.loss.eta_chordal == 0.0
