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
    n = center.shape[1]
    others = ~torch.eye(n, dtype=torch.bool, device=center.device)
    if valid is not None:
        others = others & valid.unsqueeze(1) & valid.unsqueeze(2)
    box = (c, s, hl, hw)
    if n >= PRUNE_MIN_BOXES and not torch.compiler.is_compiling():
        # Broad phase: boxes whose centres lie farther apart than their half diagonals (plus a
        # margin far above rounding) cannot touch, so the exact test runs on the other pairs
        # only, with the same operations on the same values. On a crowded road (100
        # vehicles) the all-pairs test was most of the step's [B, N, N] work; a compiled
        # step keeps its fixed shapes.
        diag = torch.sqrt(hl * hl + hw * hw)
        reach = diag.unsqueeze(1) + diag.unsqueeze(2) + PRUNE_MARGIN
        bi, ii, jj = ((dx * dx + dy * dy <= reach * reach) & others).nonzero(as_tuple=True)
        hit = pair_overlap(
            dx[bi, ii, jj],
            dy[bi, ii, jj],
            tuple(t[bi, ii] for t in box),
            tuple(t[bi, jj] for t in box),
        )
        return torch.zeros_like(others).index_put_((bi, ii, jj), hit)
    overlap = pair_overlap(
        dx,
        dy,
        tuple(t.unsqueeze(2) for t in box),
        tuple(t.unsqueeze(1) for t in box),
    )
    return overlap & others


PRUNE_MIN_BOXES = 32
"""From this many boxes per episode on, `box_overlap` tests only the pairs near enough to
touch (below it the broad phase's extra operations cost more than they save) [-]."""
PRUNE_MARGIN = 0.01
"""Slack of the broad phase [m]."""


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
