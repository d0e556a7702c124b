"""A native batched TorchRL env over `BatchedEnv`: B episode lanes, one multi-agent group.

`safecav.torchrl_env(name, num_envs=B, **make_kwargs)` returns a `torchrl.envs.EnvBase` with
`batch_size=[B]` that steps the batched simulator as it is (no per-episode Python loop). Keys:

- `("agents", "observation")` [B, A, D] float32: every key of `BatchedEnv.observe()` flattened
  and joined in `observation_spec` order, the float tables normalised
  (`safecav.envs.normalize`, meant for flat policies), the integer and boolean keys as floats;
  `env.observation_layout` gives each key's slice of D.
- `("agents", "action")` [B, A] long, Categorical(K + 1): the K policy actions and
  EMERGENCY_STOP (index K, the shield's fallback).
- `("agents", "action_mask")` [B, A, K + 1] bool, `BatchedEnv.action_mask`: the available and
  (with a shield) safe actions, the emergency stop exactly where none is, so that no mask is
  empty. The action spec's mask is updated with it every step, so `rand_action` and TorchRL's
  masked samplers draw allowed actions.
- `("agents", "reward")` and `("agents", "cost")` [B, A, 1]: cost is its own key, as the
  batched step's own output (OmniSafe style); `("agents", "substituted")` [B, A, 1] bool marks
  actions outside the mask that the env carried out as the closest allowed one
  (`invalid_action="substitute"`, never silent).
- `done`, `terminated`, `truncated` [B, 1] bool, per episode lane.

Resets follow TorchRL's convention. A step that ends a lane's episode returns that lane's
final observation. `reset` with `"_reset"` then hands out the next episode's start, which the
batched env has already spawned during the step (so a reset after a step costs no shield
solve). `reset` without `"_reset"`, or for a lane that is not done, starts the next episode
there. `set_seed(s)` restarts the episode sequence of seed s at the next full reset; episode e
of lane b is then that of `safecav.make(name, num_envs=B, seed=s)`.

TorchRL is an optional dependency (`pip install -c constraints.txt -e ".[marl]"`).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from safecav.envs.factory import make
from safecav.envs.normalize import ObservationNormalizer

GROUP = "agents"
"""The one multi-agent group: the CAVs, in agent order."""


class FlatObservation:
    """One flat float32 vector per agent from an observation dict of `env`: every key of its
    `observation_spec` in order, the float tables normalised (`ObservationNormalizer`), the
    integer and boolean keys as floats. `layout` gives each key's columns."""

    def __init__(self, env: Any):
        self.keys = tuple(env.observation_spec)
        self._normalize = ObservationNormalizer(env.observation_spec)
        self.layout: dict[str, slice] = {}
        start = 0
        for key in self.keys:
            width = math.prod(env.observation_spec[key].shape)
            self.layout[key] = slice(start, start + width)
            start += width
        self.width = start

    def __call__(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """[b, A, D] float32 of `obs` (every key [b, A, ...])."""
        normed = self._normalize(obs)
        b, a = obs["ego"].shape[:2]
        return torch.cat([normed[key].reshape(b, a, -1).float() for key in self.keys], dim=-1)


class SafeCAVTorchRLEnv(EnvBase):
    """Scenario `name` as a batched multi-agent TorchRL env; see the module docstring."""

    batch_locked = True

    def __init__(
        self,
        name: str,
        num_envs: int,
        seed: int = 0,
        device: str | torch.device = "cpu",
        invalid_action: str = "substitute",
        **make_kwargs: Any,
    ):
        env = make(
            name,
            num_envs=num_envs,
            seed=seed,
            device=device,
            invalid_action=invalid_action,
            **make_kwargs,
        )
        super().__init__(device=env.device, batch_size=torch.Size([num_envs]))
        self.env = env
        self._seed = seed
        self._flatten = FlatObservation(env)
        self.observation_layout = self._flatten.layout
        obs, info = env.current()
        self._start = (self._flatten(obs), env.action_mask(info))
        # Lanes whose current state is a start not yet handed out by a reset: all of them at
        # first (the batched env spawns episode 0 on construction), then the lanes that a
        # step finished (it spawned their next episode).
        self._pending = torch.ones(num_envs, dtype=torch.bool, device=env.device)
        self._reseed = False
        self._make_specs(self._start[0].shape[-1])

    # --- specs ----------------------------------------------------------------------------
    def _make_specs(self, width: int) -> None:
        b, a, k1 = self.batch_size[0], self.env.num_agents, self.env.num_actions + 1
        dev, flag = self.device, torch.bool
        group = (b, a)
        self.full_observation_spec = Composite(
            {
                GROUP: Composite(
                    {
                        "observation": Unbounded(shape=(*group, width), device=dev),
                        "action_mask": Binary(n=k1, shape=(*group, k1), device=dev, dtype=flag),
                        "cost": Unbounded(shape=(*group, 1), device=dev),
                        "substituted": Binary(n=1, shape=(*group, 1), device=dev, dtype=flag),
                    },
                    shape=group,
                )
            },
            shape=(b,),
        )
        self.full_action_spec = Composite(
            {
                GROUP: Composite(
                    {"action": Categorical(n=k1, shape=group, device=dev, dtype=torch.long)},
                    shape=group,
                )
            },
            shape=(b,),
        )
        self.full_reward_spec = Composite(
            {GROUP: Composite({"reward": Unbounded(shape=(*group, 1), device=dev)}, shape=group)},
            shape=(b,),
        )
        done = Categorical(n=2, shape=(b, 1), dtype=torch.bool, device=dev)
        self.full_done_spec = Composite(
            {"done": done.clone(), "terminated": done.clone(), "truncated": done.clone()},
            shape=(b,),
        )

    def _set_mask(self, mask: torch.Tensor) -> None:
        self.full_action_spec[GROUP, "action"].update_mask(mask.clone())

    # --- EnvBase --------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:  # None: keep the episode sequence as it is
            self._seed, self._reseed = int(seed), True

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        env = self.env
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if self._reseed:
            obs, info = env.reset(seed=self._seed)
            self._reseed, self._pending[:] = False, False
            self._start = (self._flatten(obs), env.action_mask(info))
        elif mask is None:
            self._restart(~self._pending)
            self._pending[:] = False
        else:
            wanted = mask.reshape(-1).to(torch.bool)
            self._restart(wanted & ~self._pending)
            self._pending &= ~wanted
        flat, action_mask = self._start
        self._set_mask(action_mask)
        b, dev = self.batch_size, self.device
        false = torch.zeros(*b, 1, dtype=torch.bool, device=dev)
        agents = TensorDict(
            {
                "observation": flat,
                "action_mask": action_mask,
                "cost": torch.zeros(*flat.shape[:2], 1, device=dev),
                "substituted": torch.zeros(*flat.shape[:2], 1, dtype=torch.bool, device=dev),
            },
            batch_size=flat.shape[:2],
        )
        return TensorDict(
            {GROUP: agents, "done": false, "terminated": false.clone(), "truncated": false.clone()},
            batch_size=b,
            device=self.device,
        )

    def _restart(self, lanes: torch.Tensor) -> None:
        """Start the next episode in `lanes` [B] (those not already respawned by a step)."""
        if not bool(lanes.any()):
            return
        self.env.reset_lanes(lanes)
        obs, info = self.env.current()  # one shield solve for the restarted state
        self._start = (self._flatten(obs), self.env.action_mask(info))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        env = self.env
        actions = tensordict.get((GROUP, "action"))
        obs, reward, cost, terminated, truncated, info = env.step(actions)
        flat, action_mask = self._flatten(obs), env.action_mask(info)
        # The next episodes' starts, for the reset that TorchRL sends after this step.
        self._start = (flat, action_mask)
        done = terminated | truncated
        self._pending = done
        out_obs, out_mask = flat, action_mask
        if "final_index" in info:
            idx = info["final_index"]
            out_obs, out_mask = flat.clone(), action_mask.clone()
            out_obs[idx] = self._flatten(info["final_obs"])
            out_mask[idx] = env.final_action_mask(info)
        self._set_mask(out_mask)
        agents = TensorDict(
            {
                "observation": out_obs,
                "action_mask": out_mask,
                "reward": reward.unsqueeze(-1),
                "cost": cost.unsqueeze(-1),
                "substituted": info["substituted"].unsqueeze(-1),
            },
            batch_size=flat.shape[:2],
        )
        return TensorDict(
            {
                GROUP: agents,
                "done": done.unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
            },
            batch_size=self.batch_size,
            device=self.device,
        )


def torchrl_env(name: str, num_envs: int = 1, seed: int = 0, **make_kwargs: Any) -> EnvBase:
    """Scenario `name` as a batched TorchRL env of `num_envs` episode lanes (safecav.torchrl_env);
    `make_kwargs` are those of `safecav.make` (shield, comm, device, config keys...)."""
    return SafeCAVTorchRLEnv(name, num_envs=num_envs, seed=seed, **make_kwargs)


class TorchRLDriver:
    """A TorchRL policy as a safecav policy (`(obs, info) -> actions` [B, A], what
    `safecav.experiments.evaluate.run_episodes` drives): it hands the policy the tensordict the
    TorchRL env would, `("agents", "observation")` and `("agents", "action_mask")`, and reads
    `("agents", "action")`. `deterministic`: the policy's mode (greedy), else a sample."""

    def __init__(self, policy: Any, env: Any, deterministic: bool = True):
        from torchrl.envs.utils import ExplorationType

        self.policy, self.env = policy, env
        self.flatten = FlatObservation(env)
        self.mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

    def __call__(self, obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:
        from torchrl.envs.utils import set_exploration_type

        flat = self.flatten(obs)
        agents = TensorDict(
            {"observation": flat, "action_mask": self.env.action_mask(info)},
            batch_size=flat.shape[:2],
        )
        td = TensorDict({GROUP: agents}, batch_size=flat.shape[:1], device=flat.device)
        with torch.no_grad(), set_exploration_type(self.mode):
            return self.policy(td).get((GROUP, "action"))
