"""safecav's BenchMARL tasks: specs, config errors, and BenchMARL's own Experiment running
on-policy (MAPPO, IPPO) and value-based (IQL, QMIX) algorithms with the shield's mask."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("benchmarl")
from benchmarl.algorithms import IppoConfig, IqlConfig, MappoConfig, QmixConfig  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from safecav.config import ConfigError  # noqa: E402
from safecav.envs.benchmarl_tasks import SafeCAVTask  # noqa: E402

ALGORITHMS = {"mappo": MappoConfig, "ippo": IppoConfig, "iql": IqlConfig, "qmix": QmixConfig}


def test_every_scenario_is_a_task_with_the_env_s_specs():
    import safecav

    names = {t.name.lower().replace("_", "-") for t in SafeCAVTask}
    assert names == set(safecav.SCENARIO_NAMES)
    task = SafeCAVTask.HIGHWAY_HARD.get_task({"shield": "mask", "comm": False})
    env = task.get_env_fun(num_envs=3, continuous_actions=False, seed=1, device="cpu")()
    assert env.batch_size == torch.Size([3]) and not env.env.comm
    assert task.group_map(env) == {"agents": [f"cav_{i}" for i in range(5)]}
    assert list(task.observation_spec(env)["agents"].keys()) == ["observation"]
    assert list(task.action_mask_spec(env)["agents"].keys()) == ["action_mask"]
    assert task.action_spec(env)["agents", "action"].n == env.env.num_actions + 1
    cfg = env.env.config
    assert task.max_steps(env) == round(cfg.horizon / cfg.dt)


def test_task_config_errors_name_the_valid_keys():
    with pytest.raises(ConfigError, match="valid keys.*shield"):
        SafeCAVTask.HIGHWAY.get_task({"sheild": "mask"})
    task = SafeCAVTask.HIGHWAY.get_task()
    with pytest.raises(ConfigError, match="discrete actions"):
        task.get_env_fun(2, continuous_actions=True, seed=0, device="cpu")


def tiny_config(tmp_path) -> ExperimentConfig:
    cfg = ExperimentConfig.get_from_yaml()
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.max_n_frames = 160  # two iterations of 8 lanes x 10 steps
    cfg.on_policy_collected_frames_per_batch = cfg.off_policy_collected_frames_per_batch = 80
    cfg.on_policy_n_envs_per_worker = cfg.off_policy_n_envs_per_worker = 8
    cfg.on_policy_n_minibatch_iters, cfg.on_policy_minibatch_size = 2, 40
    cfg.off_policy_n_optimizer_steps, cfg.off_policy_train_batch_size = 2, 32
    cfg.off_policy_memory_size = 1000
    cfg.evaluation, cfg.render, cfg.loggers, cfg.create_json = False, False, [], False
    cfg.checkpoint_at_end, cfg.checkpoint_interval = False, 0
    cfg.save_folder = str(tmp_path)
    return cfg


@pytest.mark.parametrize("algorithm", sorted(ALGORITHMS))
def test_benchmarl_experiment_trains_on_the_shielded_env(algorithm, tmp_path):
    torch.manual_seed(0)
    task = SafeCAVTask.HIGHWAY.get_task({"shield": "mask", "overrides": {"horizon": 3.0}})
    experiment = Experiment(
        task=task,
        algorithm_config=ALGORITHMS[algorithm].get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=tiny_config(tmp_path),
    )
    before = [p.detach().clone() for p in experiment.policy.parameters()]
    experiment.run()
    assert experiment.total_frames == 160
    after = list(experiment.policy.parameters())
    assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True))


def test_benchmarl_mappo_learns_on_highway_under_the_shield(tmp_path):
    """Issue 31: a short BenchMARL MAPPO run (10 iterations of 64 lanes x 50 steps, training
    seed 0) beats its own initial policy on 64 held-out episodes (test seeds), both sampling
    their actions; measured: 3095 -> 3356 on 32 episodes (greedy after training: 3694)."""
    from safecav.experiments.third_party import evaluate_policy

    torch.manual_seed(0)
    cfg = tiny_config(tmp_path)
    cfg.on_policy_n_envs_per_worker, cfg.on_policy_collected_frames_per_batch = 64, 64 * 50
    cfg.on_policy_n_minibatch_iters, cfg.on_policy_minibatch_size = 8, 800
    cfg.max_n_frames, cfg.lr = 10 * 64 * 50, 1e-3
    experiment = Experiment(
        task=SafeCAVTask.HIGHWAY.get_task({"shield": "mask"}),
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=cfg,
    )

    def held_out_return() -> float:
        metrics = evaluate_policy(
            experiment.policy, "highway", 64, shield="mask", deterministic=False
        ).metrics
        assert not metrics["collided"].any()  # the shield holds under a third-party learner
        return float(metrics["return"].mean())

    before = held_out_return()
    experiment.run()
    after = held_out_return()
    assert after > before + 50.0, (before, after)
