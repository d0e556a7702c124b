"""PettingZoo `ParallelEnv` over one episode lane of a safecav scenario.

Agents are the CAVs `cav_0 .. cav_{A-1}`. Each observation is one agent's slice of the batched
observation dict plus `action_mask` [K+1] int8 (`BatchedEnv.action_mask`). The action space is
Discrete(K+1): the K policy actions and EMERGENCY_STOP (index K, the shield's fallback). The
mask holds the policy actions that are available now (and, with a shield, safe), and the
emergency stop exactly where none of them is: a mask is never empty, so masked samplers
(TorchRL's `MaskedCategorical`, BenchMARL) always have an action, and a masked policy has the
choices safecav's own policies have. Cost is a separate output of the batched step (OmniSafe
style); here it is `infos[agent]["cost"]`.

Every element of `action_space(agent)` is a legal input to `step` (the ecosystem's convention;
masks say which actions are sensible). With the default `invalid_action="substitute"` an action
outside the mask is carried out as the closest allowed action (`BatchedEnv.substitute_actions`:
the same lane change where possible, else keep the lane, at the nearest nominal acceleration;
EMERGENCY_STOP when the shield finds no action safe). A substitution is never silent: every step's
`infos[agent]` has `executed_action` (int) and `substituted` (bool), and the episode metrics count
`substitutions`. `invalid_action="raise"` refuses such an action with ValueError instead, as
`BatchedEnv.step` does by default.

An agent whose vehicle has left the scene is terminated and removed from `agents`; when the lane's
episode ends (CAV collision, all CAVs gone, or the horizon) every remaining agent is terminated or
truncated, the returned observation is the episode's final state (never the next episode's start,
which the batched env has already spawned), and `agents` stays empty until `reset`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pettingzoo
import torch
from gymnasium import spaces

from safecav.envs.factory import make
from safecav.sim.actions import KEEP_LANE_SPEED
from safecav.sim.features import EGO
from safecav.sim.sensing import SOURCE_INFRA

AgentObs = dict[str, np.ndarray]

_FLOAT_KEYS = ("ego", "vehicles", "map")
_BINARY_KEYS = ("known", "map_mask")
_INT_KEYS = ("source", "intention")


class SafeCAVParallelEnv(pettingzoo.ParallelEnv):
    """One episode lane of scenario `name` as a PettingZoo parallel environment.

    `overrides` are those of `safecav.make` (scenario / world config keys, `comm`, `device`,
    `shield`); `invalid_action` is "substitute" (default) or "raise", see the module docstring.
    Episode e after `reset(seed=s)` is the same episode as lane 0, episode e of
    `safecav.make(name, num_envs=1, seed=s)`; `reset()` without a seed starts the next episode.
    """

    metadata = {"name": "safecav_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}
    render_dpi = 100
    """Resolution of `render()`'s image [dots per inch]: 750 px wide."""

    def __init__(
        self,
        name: str,
        seed: int = 0,
        render_mode: str | None = None,
        invalid_action: str = "substitute",
        **overrides: Any,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self._renderer = None  # made by the first render() and reused: one figure, one scale
        self.env = make(name, num_envs=1, seed=seed, invalid_action=invalid_action, **overrides)
        self.name = name
        a = self.env.num_agents
        self.possible_agents: list[str] = [f"cav_{i}" for i in range(a)]
        self.agents: list[str] = []
        self.action_names = self.env.action_names
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        # Built once: the API expects the very same space object on every call.
        obs_space = self._make_observation_space()
        self.observation_spaces = {agent: obs_space for agent in self.possible_agents}
        self.action_spaces = {
            agent: spaces.Discrete(self.env.num_actions + 1) for agent in self.possible_agents
        }
        # The batched env spawns episode 0 on construction; the first reset() hands it out.
        self._fresh_pending = True

    # --- spaces ---------------------------------------------------------------------------
    def _make_observation_space(self) -> spaces.Dict:
        env = self.env
        # BatchedEnv exposes no observation shapes; read them off the freshly spawned state.
        probe = {key: tuple(v.shape[2:]) for key, v in env.observe().items()}
        n, k = env.num_vehicles, env.num_actions
        inf = np.inf
        fields: dict[str, spaces.Space] = {}
        for key in _FLOAT_KEYS:
            fields[key] = spaces.Box(-inf, inf, shape=probe[key], dtype=np.float32)
        for key in _BINARY_KEYS:
            fields[key] = spaces.MultiBinary(probe[key][0])
        fields["source"] = spaces.Box(0, SOURCE_INFRA, shape=(n,), dtype=np.int64)
        # Intention: -1 (none) .. K (emergency stop is also a valid last action).
        fields["intention"] = spaces.Box(-1, env.emergency_stop, shape=(n,), dtype=np.int64)
        fields["action_mask"] = spaces.MultiBinary(k + 1)
        return spaces.Dict(fields)

    def observation_space(self, agent: str) -> spaces.Space:
        """One agent's observation space (a Dict of Boxes / MultiBinary)."""
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> spaces.Space:
        """Discrete(K+1): the K policy actions and EMERGENCY_STOP (index K = env.emergency_stop,
        the shield's fallback); every element is a legal action, `action_mask` says which are
        allowed now."""
        return self.action_spaces[self._check_agent(agent)]

    def _check_agent(self, agent: str) -> str:
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        return agent

    # --- API --------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, AgentObs], dict[str, dict[str, Any]]]:
        """Start an episode; `seed` restarts the episode sequence of that seed (reproducible)."""
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
        env = self.env
        if seed is not None:
            obs, info = env.reset(seed=int(seed))
            avail = env.action_mask(info)
        else:
            if not self._fresh_pending:
                env.reset_lanes(torch.ones(1, dtype=torch.bool, device=env.device))
            # reset() would restart at episode 0: read the lane's next episode as it is.
            obs, info = env.current()
            avail = env.action_mask(info)
        self._fresh_pending = False
        self.agents = list(self.possible_agents)
        observations = self._split_obs(obs, avail[0])
        infos = {ag: {"action_mask": observations[ag]["action_mask"].copy()} for ag in self.agents}
        return observations, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply one action per live agent -> obs, rewards, terminations, truncations, infos."""
        if not self.agents:
            raise ValueError("no live agents: the episode has ended (or never began); call reset()")
        act = self._action_tensor(actions)
        env = self.env
        obs, reward, cost, terminated, truncated, info = env.step(act)
        done = bool(terminated[0] or truncated[0])
        if done:
            # The lane has already been re-spawned: report the final state instead.
            obs = info["final_obs"]
            avail = env.final_action_mask(info)
            self._fresh_pending = True
        else:
            avail = env.action_mask(info)
        alive = obs["ego"][0, :, EGO["alive"]] > 0.5  # [A]
        live = self.agents
        observations = self._split_obs(obs, avail[0], live)
        rewards = {ag: float(reward[0, self._index[ag]]) for ag in live}
        if done:
            term = {ag: bool(terminated[0]) for ag in live}
            trunc = {ag: bool(truncated[0]) for ag in live}
        else:
            term = {ag: not bool(alive[self._index[ag]]) for ag in live}
            trunc = dict.fromkeys(live, False)
        executed, substituted = info["executed_actions"][0], info["substituted"][0]
        infos: dict[str, dict[str, Any]] = {}
        for ag in live:
            i = self._index[ag]
            infos[ag] = {
                "cost": float(cost[0, i]),
                "action_mask": observations[ag]["action_mask"].copy(),
                "executed_action": int(executed[i]),
                "substituted": bool(substituted[i]),
            }
        if done:
            metrics = _python_metrics(info["episode"])
            for ag in live:
                infos[ag]["episode"] = dict(metrics)
        self.agents = [ag for ag in live if not (term[ag] or trunc[ag])]
        return observations, rewards, term, trunc, infos

    def render(self) -> np.ndarray:
        """The current scene as an RGB image [H, W, 3] uint8 (render_mode="rgb_array").

        Drawn as `safecav.viz.video` draws video frames: the view's size in metres and
        the image's size in pixels are fixed by the first call (until `close`), and the view
        follows the alive CAVs. After an episode has ended (until `reset`), the batched
        lane already holds the next episode's start, and that is what is drawn.
        """
        if self.render_mode is None:
            raise RuntimeError(
                'render() needs a render mode: create the env with render_mode="rgb_array" '
                f"(allowed render modes: {self.metadata['render_modes']})"
            )
        from safecav.viz.video import SceneRenderer  # matplotlib only when rendering

        env = self.env
        state = env.state.select(torch.zeros(1, dtype=torch.long, device=env.device))
        if self._renderer is None:
            self._renderer = SceneRenderer(env, state, dpi=self.render_dpi)
        return self._renderer.frame(state).image

    def close(self) -> None:
        self.agents = []
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def state(self) -> np.ndarray:
        """A global state for centralised critics: all agents' ego features, [A * F_e] float32."""
        obs = self.env.observe()
        return obs["ego"][0].reshape(-1).cpu().numpy().astype(np.float32)

    # --- conversions ------------------------------------------------------------------------
    def _split_obs(
        self, obs: dict[str, torch.Tensor], avail: torch.Tensor, agents: list[str] | None = None
    ) -> dict[str, AgentObs]:
        """Per-agent numpy slices of a batch-1 observation dict (obs[key] [1, A, ...])."""
        agents = self.agents if agents is None else agents
        keys = (*_FLOAT_KEYS, *_BINARY_KEYS, *_INT_KEYS)
        host = {key: obs[key][0].detach().cpu() for key in keys}
        arrays = {key: host[key].to(torch.float32).numpy() for key in _FLOAT_KEYS}
        arrays.update({key: host[key].to(torch.int8).numpy() for key in _BINARY_KEYS})
        arrays.update({key: host[key].to(torch.int64).numpy() for key in _INT_KEYS})
        arrays["action_mask"] = avail.detach().cpu().to(torch.int8).numpy()
        out: dict[str, AgentObs] = {}
        for ag in agents:  # a dict per agent is what the PettingZoo API hands out
            i = self._index[ag]
            out[ag] = {key: value[i].copy() for key, value in arrays.items()}
        return out

    def _action_tensor(self, actions: dict[str, Any]) -> torch.Tensor:
        """Check the actions dict against the live agents; [1, A] long for BatchedEnv.step."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> int, got {type(actions).__name__}")
        live = set(self.agents)
        missing = [ag for ag in self.agents if ag not in actions]
        extra = sorted(set(actions) - live)
        if missing:
            raise ValueError(
                f"actions is missing live agent(s) {missing}; live agents: {self.agents}"
            )
        if extra:
            raise ValueError(
                f"actions given for agent(s) {extra} that are not live; live agents: {self.agents}"
            )
        values = [KEEP_LANE_SPEED] * len(self.possible_agents)  # departed agents: ignored
        for ag, a in actions.items():
            arr = np.asarray(a)
            if arr.shape != () or not np.issubdtype(arr.dtype, np.integer):
                raise ValueError(f"action of {ag} must be one integer, got {a!r}")
            values[self._index[ag]] = int(arr)
        return torch.tensor([values], dtype=torch.long, device=self.env.device)


def _python_metrics(episode: dict[str, torch.Tensor]) -> dict[str, float | int | bool | None]:
    """Lane 0's episode metrics as python scalars (bool stays bool, integers stay int).

    A metric that never happened (NaN in the batched metrics, e.g. `time_to_pass` of an episode
    that did not pass) is None: NaN != NaN would break every equality check of infos, such as
    PettingZoo's seed test.
    """
    out: dict[str, float | int | bool | None] = {}
    for key, value in episode.items():
        v = value[0]
        if v.dtype == torch.bool:
            out[key] = bool(v)
        elif v.dtype.is_floating_point:
            out[key] = None if bool(v.isnan()) else float(v)
        else:
            out[key] = int(v)
    return out


def parallel_env(name: str, seed: int = 0, **overrides: Any) -> SafeCAVParallelEnv:
    """A PettingZoo ParallelEnv over one episode lane of scenario `name` (safecav.parallel_env)."""
    return SafeCAVParallelEnv(name, seed=seed, **overrides)
