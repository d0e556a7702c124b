"""The policy of a trained run folder: its agents' networks acting greedily (or sampling)
over the safe set, for any env of the same action count."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from safecav.algo.hold import DecisionHold
from safecav.algo.runs import load_policy
from safecav.config import ConfigError
from safecav.models import (
    FrameStack,
    agent_outputs,
    build_graph,
    encoder_input,
    graph_config,
    masked_distribution,
)
from safecav.policies.base import Policy, safe_set


def trained_policy(run_dir: Path | str, env, greedy: bool = True, seed: int = 0) -> Policy:
    """A policy (obs, info) -> actions of the agents trained in `run_dir`, for any env.

    A run trained with held decisions (TrainConfig.hold) holds them here too, the shield
    checking every step. Agents beyond the trained count use the mean of the trained agents'
    parameters. The policy keeps its own frame history and restarts it on lanes whose episode
    just ended.
    """
    cfg, agents, mcfg = load_policy(run_dir, device=str(env.device))
    if env.num_actions != mcfg.num_actions:
        raise ConfigError(
            f"the run was trained with {mcfg.num_actions} actions, env has {env.num_actions}"
        )
    # Each frame is encoded once, when it arrives, and its token reused over the T windows it
    # is in (as the trainer does), instead of encoding the whole window at every step.
    tokens = FrameStack(mcfg.num_frames, frame_dim=2)
    gen = torch.Generator(device=env.device).manual_seed(seed)
    hold = DecisionHold(cfg.hold, env.num_envs, env.num_agents, env.device, cfg.hold_release)
    first = [True]
    graph_cfg: list[Any] = [None]  # the env's slot counts are fixed: set on the first call

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:
        reset = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
        if first[0]:
            reset[:] = True
            first[0] = False
        if "final_index" in info:
            reset[info["final_index"]] = True
        with torch.no_grad():
            if graph_cfg[0] is None:
                graph_cfg[0] = graph_config(mcfg, obs)
            frame = encoder_input(mcfg, build_graph(obs, graph_cfg[0]))
            tokens.push({"tok": agents.call("encoder.encode_frames", frame)}, reset)
            logits, _, _ = agent_outputs(agents, tokens.window()["tok"])
        safe = safe_set(info)
        emergency = ~safe.any(-1)
        if greedy:
            masked = torch.where(safe, logits, torch.full_like(logits, -torch.inf))
            action = masked.argmax(-1)
        else:
            probs = masked_distribution(logits, safe, 0.0).probs
            action = torch.multinomial(probs.view(-1, probs.shape[-1]), 1, generator=gen)
            action = action.view(probs.shape[:-1])
        action = torch.where(emergency, env.emergency_stop, action)
        hold.restart(reset)
        return hold.apply(action, safe, emergency)[0]

    return act


__all__ = ["trained_policy"]
