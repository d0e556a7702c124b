"""Oriented-box collisions by the separating-axis test, batched over all pairs."""

from __future__ import annotations

import torch


def box_overlap(
    center: torch.Tensor,  # [B, N, 2] [m]
    heading: torch.Tensor,  # [B, N] [rad]
    length: torch.Tensor,  # [B, N] [m]
    width: torch.Tensor,  # [B, N] [m]
    valid: torch.Tensor | None = None,  # [B, N] bool, boxes that take part
) -> torch.Tensor:
    """Pairwise overlap of oriented boxes, [B, N, N] bool, False on the diagonal.

    Two convex boxes are disjoint iff one of the four edge normals separates their projections.
    """
    u = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)  # [B, N, 2]
    w = torch.stack([-u[..., 1], u[..., 0]], dim=-1)
    half_l = (length / 2).unsqueeze(-1)  # [B, N, 1]
    half_w = (width / 2).unsqueeze(-1)
    axes = torch.stack([u, w], dim=-2)  # [B, N, 2 axes, 2]
    delta = center.unsqueeze(1) - center.unsqueeze(2)  # [B, i, j, 2] from i to j

    # Axes of box i, broadcast over j: [B, i, 1, 2, 2]; of box j, over i: [B, 1, j, 2, 2].
    all_axes = torch.cat(
        [axes.unsqueeze(2).expand(-1, -1, axes.shape[1], -1, -1),
         axes.unsqueeze(1).expand(-1, axes.shape[1], -1, -1, -1)],
        dim=-2,
    )  # [B, i, j, 4, 2]
    ui, wi = u.unsqueeze(2).unsqueeze(3), w.unsqueeze(2).unsqueeze(3)  # [B, i, 1, 1, 2]
    uj, wj = u.unsqueeze(1).unsqueeze(3), w.unsqueeze(1).unsqueeze(3)  # [B, 1, j, 1, 2]
    li, bi = half_l.unsqueeze(2).unsqueeze(3)[..., 0], half_w.unsqueeze(2).unsqueeze(3)[..., 0]
    lj, bj = half_l.unsqueeze(1).unsqueeze(3)[..., 0], half_w.unsqueeze(1).unsqueeze(3)[..., 0]
    r_i = li * (all_axes * ui).sum(-1).abs() + bi * (all_axes * wi).sum(-1).abs()  # [B,i,j,4]
    r_j = lj * (all_axes * uj).sum(-1).abs() + bj * (all_axes * wj).sum(-1).abs()
    dist = (all_axes * delta.unsqueeze(-2)).sum(-1).abs()
    overlap = (dist <= r_i + r_j).all(-1)  # [B, i, j]
    n = center.shape[1]
    eye = torch.eye(n, dtype=torch.bool, device=center.device)
    overlap = overlap & ~eye
    if valid is not None:
        overlap = overlap & valid.unsqueeze(1) & valid.unsqueeze(2)
    return overlap
