"""One parameter set per agent, all agents evaluated in one vectorised call.

CMAA2C keeps an actor, critic and cost critic per agent and drives them together by consensus
(docs/design.md "CMAA2C"). `PerAgent(model, A)` stacks A copies of a model's parameters into tensors
[A, ...] and runs any of the model's methods for all agents at once with torch.func.vmap over
the agent dimension of the inputs, so there is no Python loop over agents, and a consensus step
is one matmul per parameter tensor (`mix_`).

Transfer to more agents (trained with 3 CAVs, tested with 5): agents beyond the trained count
use the average of the trained agents' parameters; with fewer agents the first ones are used.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn
from torch.func import functional_call, vmap


def _first_tensor(x: Any) -> torch.Tensor | None:
    """The first tensor in nested tuples / lists (a Graph is a tuple)."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, (tuple, list)):
        for item in x:
            found = _first_tensor(item)
            if found is not None:
                return found
    return None


def _agents_first(x: Any, agent_dim: int, contiguous: bool) -> Any:
    """Every tensor in nested tuples / lists with its agent dim moved first (a view, or a
    contiguous copy)."""
    if isinstance(x, torch.Tensor):
        moved = x.movedim(agent_dim, 0)
        return moved.contiguous() if contiguous else moved
    if isinstance(x, tuple) and hasattr(x, "_fields"):  # a NamedTuple such as Graph
        return type(x)(*(_agents_first(item, agent_dim, contiguous) for item in x))
    if isinstance(x, (tuple, list)):
        return type(x)(_agents_first(item, agent_dim, contiguous) for item in x)
    return x


class _Dispatch(nn.Module):
    """forward(method, *args) = model.method(*args), so functional_call reaches any method."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, method: str, *args: Any) -> Any:
        target: Any = self.model
        for part in method.split("."):  # "encoder.encode_frames" reaches a submodule's method
            target = getattr(target, part)
        return target(*args)


class PerAgent(nn.Module):
    """A model with one parameter set per agent; parameters are stacked [A, ...] tensors."""

    def __init__(self, model: nn.Module, num_agents: int):
        super().__init__()
        if not isinstance(num_agents, int) or num_agents < 1:
            raise ValueError(f"num_agents must be a positive integer, got {num_agents!r}")
        if any(True for _ in model.buffers()):
            raise ValueError("PerAgent supports models without buffers (no batch norm)")
        self.num_agents = num_agents
        self.contiguous_agents = bool(getattr(model, "contiguous_agents", True))
        template = _Dispatch(copy.deepcopy(model)).to("meta")
        # Kept out of the module tree: the template's parameters are placeholders on "meta".
        object.__setattr__(self, "_template", template)
        self.names = [name for name, _ in template.named_parameters()]
        # Every agent starts from the same parameters, as consensus expects.
        self.stacked = nn.ParameterList(
            nn.Parameter(p.detach().unsqueeze(0).repeat(num_agents, *([1] * p.dim())))
            for p in _Dispatch(model).parameters()
        )

    @property
    def model(self) -> nn.Module:
        """The stacked model's architecture (its parameters are placeholders on "meta": read
        its attributes, never run it)."""
        return self._template.model

    def agent_parameters(self, num_agents: int) -> dict[str, torch.Tensor]:
        """Parameters for `num_agents` agents, name -> [num_agents, ...] (mean beyond A)."""
        out = {}
        for name, p in zip(self.names, self.stacked, strict=True):
            if num_agents <= self.num_agents:
                out[name] = p[:num_agents]
            else:
                extra = p.mean(0, keepdim=True).expand(num_agents - self.num_agents, *p.shape[1:])
                out[name] = torch.cat([p, extra], dim=0)
        return out

    def call(self, method: str, *args: Any, agent_dim: int = 1) -> Any:
        """`model.method(*args)` per agent; tensors in args carry agents at `agent_dim`.

        E.g. call("forward", window) with window Graph [B, A, T, ...] -> outputs [B, A, ...];
        call("encoder.encode_frames", frames, agent_dim=2) for rollout frames [L, B, A, ...].
        """
        first = _first_tensor(args)
        if first is None:
            raise ValueError("PerAgent.call needs at least one tensor argument")
        a = first.shape[agent_dim]
        params = self.agent_parameters(a)

        def one(p: dict[str, torch.Tensor], *xs: Any) -> Any:
            return functional_call(self._template, p, (method, *xs))

        # vmap over a dim other than the first makes its batching rules copy and, for a matmul
        # of a batch of graphs with a weight, expand the weight to every graph and reduce the
        # per-graph gradients. One contiguous agents-first copy up front is faster for the
        # GCN-Transformer's update; a model that flattens its inputs first (FC) is faster
        # without the copy, so the model says (`contiguous_agents`, default True).
        inputs = _agents_first(args, agent_dim, self.contiguous_agents)
        return vmap(one, in_dims=(0, *([0] * len(args))), out_dims=agent_dim)(params, *inputs)

    def train(self, mode: bool = True) -> PerAgent:
        """Set train / eval mode, on the unregistered template too."""
        self._template.train(mode)
        return super().train(mode)

    def forward(self, *args: Any) -> Any:
        """`call("forward", *args)`: for ActorCriticCost, window [B, A, T, ...] -> [B, A, ...]."""
        return self.call("forward", *args)

    @torch.no_grad()
    def mix_(self, weights: torch.Tensor) -> None:
        """Consensus step theta_i <- sum_j W_ij theta_j in place, `weights` [A, A]."""
        if weights.shape != (self.num_agents, self.num_agents):
            raise ValueError(
                f"weights must be [{self.num_agents}, {self.num_agents}], got "
                f"{tuple(weights.shape)}"
            )
        for p in self.stacked:
            p.copy_((weights.to(p.dtype) @ p.reshape(self.num_agents, -1)).view_as(p))

    @torch.no_grad()
    def spread(self) -> float:
        """max over parameters of |theta_i - mean_j theta_j| (how far apart the agents are)."""
        return max(float((p - p.mean(0, keepdim=True)).abs().max()) for p in self.stacked)

    @torch.no_grad()
    def average_model(self, model: nn.Module) -> nn.Module:
        """A copy of `model` (same architecture) holding the agents' mean parameters."""
        out = copy.deepcopy(model)
        for (_, dst), p in zip(_Dispatch(out).named_parameters(), self.stacked, strict=True):
            dst.copy_(p.mean(0))
        return out
