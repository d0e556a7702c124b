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

    Two convex boxes are disjoint iff one of the four edge normals (u_i, w_i, u_j, w_j) separates
    their projections. With D = psi_j - psi_i, box j projects onto u_i with radius
    l_j |cos D| + b_j |sin D| (l, b half length and half width), and so on for the other axes;
    written out per component because tiny trailing dims are slow in torch.
    """
    c, s = torch.cos(heading), torch.sin(heading)
    hl, hw = length / 2, width / 2
    dx = center[..., 0].unsqueeze(1) - center[..., 0].unsqueeze(2)  # [B, i, j]
    dy = center[..., 1].unsqueeze(1) - center[..., 1].unsqueeze(2)
    overlap = pair_overlap(
        dx,
        dy,
        (c.unsqueeze(2), s.unsqueeze(2), hl.unsqueeze(2), hw.unsqueeze(2)),
        (c.unsqueeze(1), s.unsqueeze(1), hl.unsqueeze(1), hw.unsqueeze(1)),
    )
    n = center.shape[1]
    overlap = overlap & ~torch.eye(n, dtype=torch.bool, device=center.device)
    if valid is not None:
        overlap = overlap & valid.unsqueeze(1) & valid.unsqueeze(2)
    return overlap


def pair_overlap(
    dx: torch.Tensor,  # centre of box j minus centre of box i, x [m]
    dy: torch.Tensor,  # and y [m]
    box_i: tuple[torch.Tensor, ...],  # (cos psi, sin psi, half length, half width) of box i
    box_j: tuple[torch.Tensor, ...],  # the same of box j
) -> torch.Tensor:
    """Whether boxes i and j overlap (the separating-axis test of `box_overlap`), elementwise
    over broadcastable inputs: for pairs known in advance, without the [N, N] table."""
    ci, si, li, bi = box_i
    cj, sj, lj, bj = box_j
    cos_d = (ci * cj + si * sj).abs()  # |cos(psi_j - psi_i)|
    sin_d = (ci * sj - si * cj).abs()
    on_ui = (dx * ci + dy * si).abs() <= li + lj * cos_d + bj * sin_d
    on_wi = (-dx * si + dy * ci).abs() <= bi + lj * sin_d + bj * cos_d
    on_uj = (dx * cj + dy * sj).abs() <= lj + li * cos_d + bi * sin_d
    on_wj = (-dx * sj + dy * cj).abs() <= bj + li * sin_d + bi * cos_d
    return on_ui & on_wi & on_uj & on_wj
