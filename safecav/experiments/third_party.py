"""Third-party learners as harness methods: BenchMARL's MAPPO and IPPO, trained through
BenchMARL's own `Experiment` on a safecav task (safecav/envs/benchmarl_tasks.py) with the
harness's budget in transitions, saved as a state dict, and tested by safecav's own evaluation
(`run_episodes` through `TorchRLDriver`): the same held-out episodes, shield and intervals as
every other row of Table II. Needs the optional extra `marl`; BenchMARL is imported only when a
run is trained or loaded.
"""

from __future__ import annotations

import dataclasses
import io
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from safecav.config import ConfigError
from safecav.envs.factory import make
from safecav.experiments.evaluate import EvalResult, run_episodes
from safecav.files import atomic_write_bytes
from safecav.protocol import TEST_SEED_BASE, is_test_seed

THIRD_PARTY = ("mappo", "ippo")
"""The third-party algorithms the harness can add (BenchMARL's configs of the same names)."""
POLICY_FILE = "policy.pt"
SETTINGS_FILE = "third_party.json"


def row_name(algorithm: str) -> str:
    """The Table II row of a third-party algorithm."""
    return f"{algorithm} (BenchMARL)"


@dataclass(frozen=True)
class ThirdPartySettings:
    """What a third-party run was trained with (kept beside its policy, to rebuild it)."""

    scenario: str
    algorithm: str
    seed: int
    """Training seed: BenchMARL's and the training env's (safecav/protocol.py's range)."""
    frames: int
    """Transitions (lane-steps) of training [-], the harness's `train_steps`."""
    num_envs: int = 64
    """Training lanes B [-]."""
    rollout: int = 50
    """Steps per lane and iteration [-]."""
    lr: float = 1e-3
    """Adam step size: BenchMARL's default 5e-5 barely moves within the harness's budgets; 1e-3
    learned in tests/envs/test_benchmarl_tasks.py."""
    minibatch_iters: int = 8
    minibatch_size: int = 800
    env: dict[str, Any] = field(default_factory=dict)
    """safecav.make overrides of training (the harness's `env`)."""

    def validate(self) -> None:
        if self.algorithm not in THIRD_PARTY:
            raise ConfigError(f"algorithm: one of {', '.join(THIRD_PARTY)}, got {self.algorithm!r}")
        for name in ("frames", "num_envs", "rollout", "minibatch_iters", "minibatch_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name}: a positive integer, got {value!r}")


def experiment(settings: ThirdPartySettings, folder: str | Path):
    """BenchMARL's `Experiment` for `settings` (BenchMARL's default algorithm and MLP configs
    otherwise), writing nothing but into `folder`."""
    try:
        from benchmarl.algorithms import IppoConfig, MappoConfig
        from benchmarl.experiment import Experiment, ExperimentConfig
        from benchmarl.models.mlp import MlpConfig

        from safecav.envs.benchmarl_tasks import SafeCAVTask  # BenchMARL: the optional extra
    except ImportError as err:
        raise ConfigError(
            f"third-party methods need BenchMARL ({err}); install the extra: "
            'pip install -c constraints.txt -e ".[marl]"'
        ) from err
    settings.validate()
    s = settings
    cfg = ExperimentConfig.get_from_yaml()
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.on_policy_n_envs_per_worker = s.num_envs
    cfg.on_policy_collected_frames_per_batch = s.num_envs * s.rollout
    cfg.on_policy_n_minibatch_iters, cfg.on_policy_minibatch_size = (
        s.minibatch_iters,
        s.minibatch_size,
    )
    cfg.max_n_frames = s.frames
    cfg.lr = s.lr
    cfg.evaluation, cfg.render, cfg.loggers, cfg.create_json = False, False, [], False
    cfg.checkpoint_at_end, cfg.checkpoint_interval, cfg.save_folder = False, 0, str(folder)
    algorithm = {"mappo": MappoConfig, "ippo": IppoConfig}[s.algorithm].get_from_yaml()
    task = SafeCAVTask[s.scenario.upper().replace("-", "_")].get_task(
        {"shield": "mask", "overrides": dict(s.env)}
    )
    return Experiment(
        task=task,
        algorithm_config=algorithm,
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=s.seed,
        config=cfg,
    )


def train_run(folder: Path, **settings: Any) -> dict[str, Any]:
    """Train a third-party run into `folder` (a harness "call" job): its policy's state dict
    (POLICY_FILE) and its settings (SETTINGS_FILE), each written atomically."""
    s = ThirdPartySettings(**settings)
    torch.manual_seed(s.seed)
    with tempfile.TemporaryDirectory() as scratch:  # BenchMARL's own files are not kept
        exp = experiment(s, scratch)
        exp.run()
    folder = Path(folder)
    # The state holds tensors and a few torch.Size entries (module metadata).
    state = {
        k: v.detach().cpu() if isinstance(v, torch.Tensor) else v
        for k, v in exp.policy.state_dict().items()
    }
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(folder / POLICY_FILE, buffer.getvalue())
    atomic_write_bytes(folder / SETTINGS_FILE, json.dumps(dataclasses.asdict(s)).encode())
    params = sum(p.numel() for p in exp.policy.parameters())
    return {"frames": exp.total_frames, "num_params": params}


def load_policy(run: Path, env: Any, greedy: bool = True):
    """The trained policy of a third-party run folder as a safecav policy on `env`
    (`TorchRLDriver`); the state dict is loaded with weights_only=True."""
    from safecav.envs.torchrl_env import TorchRLDriver  # TorchRL: the optional extra

    run = Path(run)
    settings = ThirdPartySettings(**json.loads((run / SETTINGS_FILE).read_text()))
    with tempfile.TemporaryDirectory() as scratch:
        policy = experiment(settings, scratch).policy
    state = torch.load(run / POLICY_FILE, map_location="cpu", weights_only=True)
    policy.load_state_dict(state)
    return TorchRLDriver(policy, env, deterministic=greedy)


def evaluate_policy(
    policy: Any,
    name: str,
    episodes: int,
    seed: int = TEST_SEED_BASE,
    deterministic: bool = True,
    **make_kwargs: Any,
) -> EvalResult:
    """safecav's evaluation of a TorchRL `policy` on `episodes` held-out episodes of scenario
    `name`: the first episode of each of `episodes` lanes of `seed` (default the first test
    seed), driven by `run_episodes` as every safecav policy is (`TorchRLDriver`); its
    `metrics` hold one value per episode, `summary()` the intervals."""
    from safecav.envs.torchrl_env import TorchRLDriver  # TorchRL: the optional extra

    if not is_test_seed(seed):
        raise ValueError(
            f"evaluate_policy tests on held-out seeds (>= {TEST_SEED_BASE}), got seed {seed}"
        )
    env = make(name, num_envs=episodes, seed=seed, **make_kwargs)
    driver = TorchRLDriver(policy, env, deterministic)
    return run_episodes(env, driver, episodes, progress=False)
