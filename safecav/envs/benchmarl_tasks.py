"""BenchMARL tasks over the batched TorchRL env: one task per scenario, through BenchMARL's own
extension point (a `Task` enum with its `TaskClass`), so that its `Experiment` trains MAPPO,
IPPO, QMIX, IQL... on safecav with the shield's mask as the action mask.

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from safecav.envs.benchmarl_tasks import SafeCAVTask

    task = SafeCAVTask.HIGHWAY.get_task({"shield": "mask", "comm": True})
    Experiment(task, MappoConfig.get_from_yaml(), MlpConfig.get_from_yaml(),
               MlpConfig.get_from_yaml(), seed=0, config=ExperimentConfig.get_from_yaml()).run()

A task's config is `SafeCAVTaskConfig` (a misspelt key is an error naming the valid ones).
BenchMARL builds its training and its evaluation env with the same seed; held-out results come
from safecav's own test seeds instead (docs/design.md, "Held-out protocol"). Needs the optional
extra `marl`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from safecav.config import ConfigError
from safecav.envs.torchrl_env import GROUP, torchrl_env


@dataclass(frozen=True)
class SafeCAVTaskConfig:
    """The settings of a safecav BenchMARL task."""

    shield: str = "mask"
    """The shield mode (`safecav.make`'s `shield`): "mask" gives the action mask its safe set."""
    comm: bool = True
    """V2V and infrastructure communication on."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Any other keyword of `safecav.make` (scenario, world or shield config keys)."""

    @classmethod
    def of(cls, config: dict[str, Any] | None) -> SafeCAVTaskConfig:
        config = dict(config or {})
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(config) - set(names))
        if unknown:
            raise ConfigError(f"unknown safecav task key(s) {unknown}; valid keys: {names}")
        return cls(**config)


class SafeCAVTaskClass(TaskClass):
    """A safecav scenario as a BenchMARL task (vectorised: BenchMARL's `num_envs` is B)."""

    def __init__(self, name: str, config: dict[str, Any] | None):
        super().__init__(name, config)
        self.settings = SafeCAVTaskConfig.of(config)
        self.scenario = name.lower().replace("_", "-")

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if continuous_actions:
            raise ConfigError(
                "safecav tasks have discrete actions only: choose an algorithm with discrete "
                "actions (MAPPO, IPPO, QMIX, VDN, IQL, MASAC with discrete actions...)"
            )
        s = self.settings
        kwargs = dict(shield=s.shield, comm=s.comm, device=device, **s.overrides)
        return lambda: torchrl_env(self.scenario, num_envs=num_envs, seed=seed or 0, **kwargs)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def max_steps(self, env: EnvBase) -> int:
        config = _safecav_env(env).config
        return int(math.ceil(config.horizon / config.dt - 1e-9))

    def has_render(self, env: EnvBase) -> bool:
        return False

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {GROUP: [f"cav_{i}" for i in range(_safecav_env(env).num_agents)]}

    def _group_keys(self, env: EnvBase, keep: str) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        for key in list(spec[GROUP].keys()):
            if key != keep:
                del spec[GROUP, key]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_keys(env, "observation")

    def action_mask_spec(self, env: EnvBase) -> Composite:
        return self._group_keys(env, "action_mask")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return "safecav"

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """The mean cost per agent-step of the collected batch (cost is its own key)."""
        return {"safecav/cost": float(batch.get(("next", GROUP, "cost")).mean())}


def _safecav_env(env: EnvBase):
    """The `BatchedEnv` under a (transformed) safecav TorchRL env."""
    base = getattr(env, "base_env", env)
    return base.env


class SafeCAVTask(Task):
    """safecav's scenarios as BenchMARL tasks; `get_task(config)` with a `SafeCAVTaskConfig`
    dict (None: its defaults)."""

    HIGHWAY = None
    HIGHWAY_HARD = None
    HIGHWAY_NORMAL = None
    INTERSECTION = None
    INTERSECTION_NORMAL = None

    @staticmethod
    def associated_class():
        return SafeCAVTaskClass

    def get_task(self, config: dict[str, Any] | None = None) -> TaskClass:
        # BenchMARL reads a task's default config from its own package's yaml files; safecav's
        # defaults are the dataclass's.
        return SafeCAVTaskClass(name=self.name, config=config or {})
