"""Returns and action sampling of a training cycle: n-step returns (CMAA2C) and generalised
advantage estimates (the PPO update), both cut at episode ends, and an inverse-CDF draw that
never leaves the safe set."""

from __future__ import annotations

import torch


def n_step_returns(
    rewards: torch.Tensor,  # [S, B, A]
    dones: torch.Tensor,  # [S, B] bool, episode ended after step s
    truncated: torch.Tensor,  # [S, B] bool, ended by the horizon
    values: torch.Tensor,  # [S, B, A] value of each step's state
    bootstrap: torch.Tensor,  # [B, A] value of the state after the last step
    gamma: float,
) -> torch.Tensor:
    """Discounted n-step returns R_s = r_s + gamma R_{s+1}, cut at episode ends, [S, B, A].

    A terminated episode adds nothing after its end; a truncated one bootstraps from the value
    of its last state (see module doc).
    """
    out = torch.empty_like(rewards)
    ret = bootstrap
    for s in range(rewards.shape[0] - 1, -1, -1):  # over the 16 steps of a cycle
        cut = dones[s].unsqueeze(-1)
        tail = torch.where(truncated[s].unsqueeze(-1), values[s], torch.zeros_like(ret))
        ret = rewards[s] + gamma * torch.where(cut, tail, ret)
        out[s] = ret
    return out


def gae(
    rewards: torch.Tensor,  # [S, B, A]
    dones: torch.Tensor,  # [S, B] bool, episode ended after step s
    truncated: torch.Tensor,  # [S, B] bool, ended by the horizon
    values: torch.Tensor,  # [S, B, A] value of each step's state
    bootstrap: torch.Tensor,  # [B, A] value of the state after the last step
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates (Schulman et al. 2016) and their value targets
    (advantage + value), each [S, B, A], cut at episode ends as `n_step_returns` is.

    delta_s = r_s + gamma V_{s+1} - V_s and A_s = delta_s + gamma lam A_{s+1}, where V_{s+1} is
    0 after a terminated episode and the value of its last state after a truncated one (the
    same approximation as `n_step_returns`); lam = 1 gives the n-step returns minus V, lam = 0
    the one-step TD errors.
    """
    advantages = torch.empty_like(rewards)
    next_value, next_adv = bootstrap, torch.zeros_like(bootstrap)
    for s in range(rewards.shape[0] - 1, -1, -1):  # over the steps of a cycle
        cut = dones[s].unsqueeze(-1)
        tail = torch.where(truncated[s].unsqueeze(-1), values[s], torch.zeros_like(next_value))
        following = torch.where(cut, tail, next_value)
        delta = rewards[s] + gamma * following - values[s]
        next_adv = delta + gamma * lam * torch.where(cut, torch.zeros_like(next_adv), next_adv)
        advantages[s] = next_adv
        next_value = values[s]
    return advantages, advantages + values


def sample_in_support(
    probs: torch.Tensor,  # [*, K] rows summing to about 1
    allowed: torch.Tensor,  # [*, K] bool, where probs may be positive
    u: torch.Tensor,  # [*] uniform in [0, 1)
) -> torch.Tensor:
    """Inverse-CDF draw [*] long that never lands outside `allowed & (probs > 0)`.

    A plain `(u > cdf).sum()` picks index K-1 whenever rounding leaves cdf[-1] < u, even if that
    action is unsafe. Here u is scaled by the row's own total and the draw is capped at the last
    index of the support, so every row with some support returns an action in it; a row without
    (no safe action) returns its last allowed index or 0, which the caller overrides.
    """
    support = allowed & (probs > 0)
    p = torch.where(support, probs, torch.zeros_like(probs))
    cdf = p.cumsum(-1)
    target = u * cdf[..., -1]
    drawn = (target.unsqueeze(-1) >= cdf).sum(-1)
    k = probs.shape[-1]
    ranks = torch.arange(1, k + 1, device=probs.device)
    last = (support * ranks).amax(-1) - 1  # -1 where the support is empty
    last = torch.where(last < 0, (allowed * ranks).amax(-1).sub(1).clamp(min=0), last)
    return torch.minimum(drawn, last)
