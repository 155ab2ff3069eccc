"""Pose losses: the paper's eta1 * mean ||R_hat - R||_F^2 + eta2 * mean ||t_hat - t||^2 (`--loss paper`)
and a symmetry-aware point-matching loss (`--loss pm`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    import numpy as np


def pose_loss(
    pred: torch.Tensor, target: torch.Tensor, eta_rotation: float = 1.0,
    eta_translation: float = 1.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss on the raw 12-vectors.

    Args:
        pred: (B, 12) network outputs (9 rotation entries row-major, 3 translation codes).
        target: (B, 12) ground truth in the same encoding (translation codes per the model's
            translation mode: unitless SITE codes, or metres in "absolute" mode).
        eta_rotation, eta_translation: the paper's eta1 and eta2.

    Returns:
        The scalar loss and its two terms (detached) for logging.
    """
    pred = pred.float()
    rot = (pred[:, :9] - target[:, :9]).pow(2).sum(dim=1).mean()
    trans = (pred[:, 9:] - target[:, 9:]).pow(2).sum(dim=1).mean()
    loss = eta_rotation * rot + eta_translation * trans
    return loss, {"loss_rot": rot.detach(), "loss_trans": trans.detach()}


LOSSES = ("pm", "paper")


class PointMatchingLoss(torch.nn.Module):
    """Symmetry-aware point matching, in fractions of the object's diameter (ADD's own unit).

    rotation: mean over model points x of |R_hat x - R S x|_1, minimised over the object's
    symmetry transforms S (a symmetric object's ambiguous target costs nothing); R_hat is the
    nearest rotation of the raw 3x3 output (`project_rotation`, what deployment decodes; else the
    raw output itself), and R the rotation in the model's encoding
    (`runtime.geometry.encode_rotation`: allocentric or egocentric). translation:
    |t_hat - t*|_1 with t_hat decoded from the codes with K and the crop box and t* the ground
    truth moved by the chosen symmetry's offset. Both are divided by the diameter, so a depth
    error counts exactly as much as the point error ADD would charge for it: under the paper's
    loss the depth code's term ended 30x smaller than the rotation term.

    Args:
        points: (O, M, 3) model points [m] per object index.
        sym_R: (O, S, 3, 3) symmetry rotations per object (padded with the identity).
        sym_t: (O, S, 3) symmetry translations [m] (padded with zeros).
        diameters: (O,) [m].
        translation: the model's translation mode ("site" or "absolute").
        project_rotation: match points under the projected rotation, and add
            `eta_orthogonal` x mean ||raw - projected||_F^2 (reported as `loss_orth`).
        eta_chordal: weight of the chordal rotation distance mean ||R_hat - R S||_F (reported
            as `loss_chordal`; 0: off), against the symmetry transform S the point term chose.
            It is 2 sqrt(2) sin(theta / 2) for a residual turn by theta about any axis. The point
            term charges a turn by the radius the points sit at from its axis, so an elongated
            object's spin about its long axis costs little (the dumbbell: points within 30 mm of
            its bar, diameter 200 mm); this term charges every axis alike. (A continuous
            symmetry is discretised into 64 steps, so its residual here is at most 0.07.)

    Why project: with the raw output in the point term, the loss is lowest for an uncertain
    pose at the average of its candidates, a shrunken matrix (all points pulled to the centre),
    which SVD then turns into an arbitrary rotation. Under the projection only committing to
    one rotation pays (Levinson et al. 2020, "An Analysis of SVD for Deep Rotation Estimation").
    """

    def __init__(self, points: torch.Tensor, sym_R: torch.Tensor, sym_t: torch.Tensor,
                 diameters: torch.Tensor, translation: str = "site", project_rotation: bool = False,
                 eta_orthogonal: float = 0.0, eta_chordal: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("points", points.float())
        self.register_buffer("sym_R", sym_R.float())
        self.register_buffer("sym_t", sym_t.float())
        self.register_buffer("diameters", diameters.float())
        self.translation = translation
        self.project_rotation = project_rotation
        self.eta_orthogonal = eta_orthogonal
        self.eta_chordal = eta_chordal

    def forward(self, pred: torch.Tensor, target: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                obj_index: torch.Tensor, K: torch.Tensor, box: torch.Tensor, eta_rotation: float = 1.0,
                eta_translation: float = 1.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss of (B, 12) outputs against the dataset's (B, 12) `target` (its 9 rotation
        entries), the true R (B, 3, 3) (egocentric) and t (B, 3) [m]; K (B, 3, 3) [px], box
        (B, 3) [px]; obj_index (B,). Returns the scalar and its two terms (detached)."""
        from poselectr.geometry import decode_translation_torch, project_to_so3

        pred = pred.float()
        b = pred.shape[0]
        P = self.points[obj_index]  # (B, M, 3)
        d = self.diameters[obj_index]  # (B,)
        raw = pred[:, :9].reshape(b, 3, 3)
        R_hat = project_to_so3(raw) if self.project_rotation else raw
        est = P @ R_hat.transpose(1, 2)  # (B, M, 3)
        R_net = target[:, :9].float().reshape(b, 3, 3)
        R_sym = R_net.unsqueeze(1) @ self.sym_R[obj_index]  # (B, S, 3, 3)
        gt = P.unsqueeze(1) @ R_sym.transpose(2, 3)  # (B, S, M, 3)
        per_sym = (est.unsqueeze(1) - gt).abs().sum(-1).mean(-1)  # (B, S)
        best = per_sym.detach().argmin(dim=1)
        rows = torch.arange(b, device=pred.device)
        rot = (per_sym[rows, best] / d).mean()
        t_star = t.float() + (R.float() @ self.sym_t[obj_index][rows, best].unsqueeze(-1)).squeeze(-1)
        t_hat = decode_translation_torch(pred[:, 9:], K.float(), box.float(), self.translation)
        trans = ((t_hat - t_star).abs().sum(-1) / d).mean()
        loss = eta_rotation * rot + eta_translation * trans
        parts = {"loss_rot": rot.detach(), "loss_trans": trans.detach()}
        if self.project_rotation:
            orth = (raw - R_hat.detach()).pow(2).sum((1, 2)).mean()
            loss = loss + self.eta_orthogonal * orth
            parts["loss_orth"] = orth.detach()
        if self.eta_chordal > 0:
            # sqrt with an epsilon: the norm's gradient is undefined at a perfect rotation
            diff = (R_hat - R_sym[rows, best]).pow(2).sum((1, 2))
            chordal = (diff + 1e-8).sqrt().mean()
            loss = loss + self.eta_chordal * chordal
            parts["loss_chordal"] = chordal.detach()
        return loss, parts


def point_matching_loss(points: dict[int, np.ndarray], symmetries: dict[int, tuple],
                        diameters: dict[int, float], obj_ids: list[int], translation: str,
                        n_points: int = 256, project_rotation: bool = False,
                        eta_orthogonal: float = 0.0, eta_chordal: float = 0.0) -> PointMatchingLoss:
    """Build the loss for the objects `obj_ids` (obj_index order).

    Args:
        points: obj_id -> (m, 3) model points [m] (a fixed subset of n_points is used).
        symmetries: obj_id -> (R (S, 3, 3), t (S, 3) [m]) from `poselectr.symmetry`.
        diameters: obj_id -> diameter [m].
    """
    import numpy as np

    P = []
    for o in obj_ids:
        pts = np.asarray(points[o], dtype=np.float64)
        idx = np.random.default_rng(0).choice(len(pts), size=n_points, replace=len(pts) < n_points)
        P.append(pts[idx])
    SR, ST = stack_symmetries(symmetries, obj_ids)
    return PointMatchingLoss(torch.tensor(np.stack(P)), SR, ST,
                             torch.tensor([float(diameters[o]) for o in obj_ids]), translation,
                             project_rotation, eta_orthogonal, eta_chordal)


def stack_symmetries(symmetries: dict[int, tuple], obj_ids: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-object symmetry transforms padded to one count S (identity rotations, zero offsets):
    (O, S, 3, 3) rotations and (O, S, 3) translations [m], in `obj_ids` order."""
    import numpy as np

    S = max(len(symmetries[o][0]) for o in obj_ids)
    SR, ST = [], []
    for o in obj_ids:
        Rs, ts = symmetries[o]
        pad = S - len(Rs)
        SR.append(np.concatenate([Rs, np.repeat(np.eye(3)[None], pad, 0)]))
        ST.append(np.concatenate([ts, np.zeros((pad, 3))]))
    return torch.tensor(np.stack(SR)), torch.tensor(np.stack(ST))


class CoordinateLoss(torch.nn.Module):
    """The coordinate head's loss (`poselectr.models.coord_head`), symmetry-aware.

    coordinates: mean over cells of visible fraction x |pred - x / d|_1 (x the cell's mean model
    point [m], d the diameter), divided by the visible fraction's sum, minimised over the
    object's symmetry transforms: a symmetric object seen at pose (R, t) is seen identically at
    (R S, R s + t), under which the same camera point is the model point S^T (x - s).
    visibility: binary cross-entropy of the head's logit against each cell's visible fraction.

    Args:
        sym_R: (O, S, 3, 3), sym_t: (O, S, 3) [m] from `stack_symmetries`.
        diameters: (O,) [m].
        eta_visible: weight of the visibility term.
    """

    def __init__(self, sym_R: torch.Tensor, sym_t: torch.Tensor, diameters: torch.Tensor,
                 eta_visible: float = 0.1) -> None:
        super().__init__()
        self.register_buffer("sym_R", sym_R.float())
        self.register_buffer("sym_t", sym_t.float())
        self.register_buffer("diameters", diameters.float())
        self.eta_visible = eta_visible

    def forward(self, pred: torch.Tensor, coords: torch.Tensor, visible: torch.Tensor,
                obj_index: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """pred (B, 4, g, g) head outputs; coords (B, 3, g, g) [m]; visible (B, g, g) in [0, 1];
        obj_index (B,). Returns the scalar and its terms (detached)."""
        pred = pred.float()
        b = pred.shape[0]
        d = self.diameters[obj_index].reshape(b, 1, 1)
        x = coords.float().flatten(2)  # (B, 3, N)
        # every symmetry's view of the same camera points: S^T (x - s), in diameters
        alt = self.sym_R[obj_index].transpose(2, 3) @ (x.unsqueeze(1) - self.sym_t[obj_index].unsqueeze(-1))
        alt = alt / d.unsqueeze(1)  # (B, S, 3, N)
        w = visible.float().flatten(1)  # (B, N)
        err = (pred[:, :3].flatten(2).unsqueeze(1) - alt).abs().sum(2)  # (B, S, N)
        per_sym = (err * w.unsqueeze(1)).sum(-1) / w.sum(-1).clamp_min(1e-6).unsqueeze(1)
        coord = per_sym.min(dim=1).values.mean()
        vis = torch.nn.functional.binary_cross_entropy_with_logits(pred[:, 3].flatten(1), w)
        return coord + self.eta_visible * vis, {"loss_coord": coord.detach(), "loss_visible": vis.detach()}
