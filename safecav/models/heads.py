"""Actor, critic and cost-critic heads on an encoder, and the shield-masked policy.

`ActorCriticCost(encoder, num_actions)` maps a Graph window [B, A, T, ...] to logits [B, A, K],
V [B, A] and V^C [B, A] (paper Fig. 2: the encoder output feeds the actor, critic and cost
networks). Optionally the heads also see an agent-role one-hot and the critics the team's
mean embedding (`agent_outputs` computes both for agents stacked in `PerAgent`).
`masked_distribution` turns logits and the shield's safe set into the behaviour policy:
renormalised over the safe actions, mixed with epsilon-greedy exploration over them.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.distributions import Categorical

from safecav.models.agents import PerAgent
from safecav.models.config import ModelConfig
from safecav.models.encoders import FCEncoder, GCNTransformerEncoder, make_encoder
from safecav.models.graph import Graph

ACTOR_INIT_GAIN = 0.01
"""Scale of the actor's output layer at init, so the first policy is close to uniform."""


def mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    """Linear -> ReLU -> Linear."""
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, d_out))


class ActorCriticCost(nn.Module):
    """Shared encoder with three MLP heads: actor logits, critic V, cost critic V^C."""

    def __init__(
        self,
        encoder: GCNTransformerEncoder | FCEncoder,
        num_actions: int,
        hidden: int = 64,
        agent_ids: int = 0,
        central_critic: bool = False,
    ):
        super().__init__()
        if not isinstance(num_actions, int) or num_actions < 1:
            raise ValueError(f"num_actions must be a positive integer, got {num_actions!r}")
        self.encoder = encoder
        self.num_actions = num_actions
        # PerAgent's input layout: the GCN's per-graph matmuls want agents-first copies
        self.contiguous_agents = isinstance(encoder, GCNTransformerEncoder)
        d = encoder.embed_dim
        self.agent_ids = agent_ids
        self.central_critic = central_critic
        critic_in = d + agent_ids + (d if central_critic else 0)
        self.actor = mlp(d + agent_ids, hidden, num_actions)
        self.critic = mlp(critic_in, hidden, 1)
        self.cost_critic = mlp(critic_in, hidden, 1)
        with torch.no_grad():
            self.actor[-1].weight.mul_(ACTOR_INIT_GAIN)
            self.actor[-1].bias.zero_()

    def heads(
        self,
        emb: torch.Tensor,
        role: torch.Tensor | None = None,
        team: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Embedding [*, D], role [*, R] and team embedding [*, D] (each where the model has
        them) -> (logits [*, K], value [*], cost_value [*])."""
        if (self.agent_ids and role is None) or (self.central_critic and team is None):
            raise ValueError(
                "this model's heads take the agent's role and the team's embedding: run it "
                "through safecav.models.agent_outputs (or agent_heads)"
            )
        own = emb if role is None else torch.cat([emb, role], dim=-1)
        seen = own if team is None else torch.cat([own, team], dim=-1)
        return self.actor(own), self.critic(seen).squeeze(-1), self.cost_critic(seen).squeeze(-1)

    def from_tokens(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Frame tokens [*, T, token_dim] (encoder.encode_frames) -> (logits, value, cost), for
        a model without role or team inputs (`agent_outputs` serves every model)."""
        return self.heads(self.encoder.encode_sequence(tokens))

    def forward(self, graph: Graph) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Graph window (x [B, A, T, Nn, F], ...) -> logits [B, A, K], V [B, A], V^C [B, A]."""
        return self.heads(self.encoder(graph))


def build_model(cfg: ModelConfig) -> ActorCriticCost:
    """The encoder `cfg.kind` names with actor, critic and cost heads of width head_hidden."""
    return ActorCriticCost(
        make_encoder(cfg), cfg.num_actions, cfg.head_hidden, cfg.agent_ids, cfg.central_critic
    )


def agent_roles(agent_ids: int, num_agents: int, like: torch.Tensor) -> torch.Tensor:
    """The role one-hot [num_agents, agent_ids] of agents 0..num_agents-1 (dtype and device of
    `like`). Agents beyond the trained roles (a transfer to more CAVs, which run the mean of the
    trained parameters, `PerAgent`) get the mean role 1/R, as they get the mean network."""
    eye = torch.eye(agent_ids, dtype=like.dtype, device=like.device)
    extra = torch.full((max(0, num_agents - agent_ids), agent_ids), 1.0 / max(1, agent_ids))
    return torch.cat([eye, extra.to(eye)])[:num_agents]


def agent_outputs(
    agents: PerAgent, tokens: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frame-token windows [N, A, T, D] of every agent -> logits [N, A, K], V [N, A] and V^C
    [N, A] of each agent's network, with the role and team inputs its model has."""
    model = agents.model
    if not model.agent_ids and not model.central_critic:  # the paper's heads
        return agents.call("from_tokens", tokens)
    return agent_heads(agents, agents.call("encoder.encode_sequence", tokens))


def agent_heads(
    agents: PerAgent, emb: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The heads of every agent on the encoder outputs `emb` [N, A, D], given each agent's role
    and the team's mean embedding where the model takes them."""
    model = agents.model
    n, a = emb.shape[:2]
    role = agent_roles(model.agent_ids, a, emb).expand(n, a, -1)  # [N, A, R], R may be 0
    # The team embedding carries every agent's gradient into every critic: CTDE's critic.
    team = emb.mean(1, keepdim=True).expand(n, a, -1) if model.central_critic else emb[..., :0]
    return agents.call("heads", emb, role, team)


def masked_distribution(
    logits: torch.Tensor, safe_mask: torch.Tensor, epsilon: float | torch.Tensor = 0.0
) -> Categorical:
    """`Categorical` over `masked_log_probs(logits, safe_mask, epsilon)` (see there)."""
    return Categorical(logits=masked_log_probs(logits, safe_mask, epsilon))


def masked_log_probs(
    logits: torch.Tensor, safe_mask: torch.Tensor, epsilon: float | torch.Tensor = 0.0
) -> torch.Tensor:
    """Log-probabilities [*, K] of the policy over the safe set with epsilon-greedy
    exploration inside it (normalised up to rounding; -inf on unsafe actions).

    logits [*, K], safe_mask [*, K] bool, epsilon in [0, 1] (a float or a tensor broadcastable
    to [*]). Where a row has safe actions: p = (1 - eps) softmax(logits | safe) + eps / |safe|
    on safe actions and exactly 0 (log-prob -inf) on unsafe ones. A row with no safe action is
    the caller's business (the shield's emergency stop): it gets the uniform distribution over
    all K actions, carries no gradient, and its samples must be overridden.

    Gradients are finite everywhere: unsafe logits are replaced by a finite floor before the
    softmax and only set to -inf after, so no NaN comes back through the masked branches.
    """
    if isinstance(epsilon, (int, float)) and not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    if safe_mask.shape != logits.shape:
        raise ValueError(
            f"safe_mask shape {tuple(safe_mask.shape)} must equal logits shape "
            f"{tuple(logits.shape)}"
        )
    safe = safe_mask.to(torch.bool)
    none_safe = ~safe.any(-1, keepdim=True)
    safe = safe | none_safe
    floor = torch.finfo(logits.dtype).min / 4
    z = torch.where(none_safe, torch.zeros_like(logits), logits)  # no gradient on those rows
    log_pi = torch.log_softmax(torch.where(safe, z, torch.full_like(z, floor)), dim=-1)
    eps = torch.as_tensor(epsilon, dtype=logits.dtype, device=logits.device)
    eps = torch.where(none_safe.squeeze(-1), torch.ones_like(eps), eps).unsqueeze(-1)
    n_safe = safe.sum(-1, keepdim=True).to(logits.dtype)
    # log((1 - eps) pi + eps / n), finite for eps in [0, 1]: log1p/log of 0 only where unused.
    log_keep = torch.log1p(-eps.clamp(max=1.0 - 1e-7)) + log_pi
    log_keep = torch.where(eps < 1.0, log_keep, torch.full_like(log_keep, floor))
    log_explore = torch.where(eps > 0.0, eps.clamp(min=1e-30).log(), torch.full_like(eps, floor))
    log_p = torch.logaddexp(log_keep, log_explore - n_safe.log())
    return torch.where(safe, log_p, torch.full_like(log_p, -torch.inf))
