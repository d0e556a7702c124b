"""Training runs: the run folder, resume after a kill, evaluation of a checkpoint, learning."""

import csv
import json

import pytest
import torch

import safecav
from safecav.algo.config import method_config
from safecav.experiments.cli import main
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.train import train
from safecav.models import agent_heads
from safecav.policies import trained_policy


def _cfg(method="gt-ca2c", **kw):
    base = dict(scenario="highway", num_envs=8, total_steps=8 * 16 * 4, checkpoint_every=1)
    if method == "gt-cppo":  # 4 cycles of 16 steps too, in 2 minibatches
        base.update(rollout_steps=16, minibatches=2)
    base.update(kw)
    return method_config(method, **base)


def _rows(run):
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("perf/agent_steps_per_s")
    return rows


def test_run_folder_and_refusal_to_overwrite(tmp_path):
    run = tmp_path / "run"
    train(_cfg(total_steps=8 * 16 * 2), run, progress=False)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["method"] == "gt-ca2c" and cfg["shield"] == "mask"
    assert len(_rows(run)) == 2
    assert (run / "checkpoint.pt").exists() and any((run / "tb").iterdir())
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(total_steps=8 * 16 * 2), run, progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert int(state["cycles"]) == 2


@pytest.mark.parametrize("method", ["gt-ca2c", "gt-cppo"])
def test_killed_and_resumed_run_ends_where_an_uninterrupted_one_does(tmp_path, method):
    whole = train(_cfg(method), tmp_path / "whole", progress=False)
    train(_cfg(method), tmp_path / "split", progress=False, stop_after_cycles=2)
    assert len(_rows(tmp_path / "split")) == 2
    resumed = train(_cfg(method), tmp_path / "split", resume=True, progress=False)
    assert resumed.cycles == whole.cycles == 4
    for a, b in zip(whole.agents.stacked, resumed.agents.stacked, strict=True):
        assert torch.equal(a, b)
    assert torch.equal(whole.env.state.pos, resumed.env.state.pos)
    assert _rows(tmp_path / "whole") == _rows(tmp_path / "split")


def test_resume_with_other_options_is_refused(tmp_path):
    train(_cfg(total_steps=8 * 16), tmp_path / "r", progress=False)
    with pytest.raises(Exception, match="differ"):
        train(_cfg(total_steps=8 * 16, seed=3), tmp_path / "r", resume=True, progress=False)


def test_cli_train_then_evaluate_checkpoint(tmp_path, capsys):
    run = tmp_path / "cli"
    assert (
        main(
            [
                "train",
                "--scenario",
                "highway",
                "--method",
                "fc-ca2c",
                "--steps",
                "256",
                "--num-envs",
                "8",
                "--out",
                str(run),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "evaluate",
                "--scenario",
                "highway-hard",
                "--checkpoint",
                str(run),
                "--shield",
                "mask",
                "--episodes",
                "4",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 4 and 0.0 <= out["collision_free_rate"] <= 1.0


def test_a_checkpoint_that_does_not_fit_is_a_clear_error(tmp_path, capsys):
    # A run trained by a version with other observation features: one weight of another shape.
    run = tmp_path / "old"
    train(_cfg(total_steps=8 * 16), run, progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    name = next(iter(state["agents"]))
    weight = state["agents"][name]
    state["agents"][name] = torch.zeros(*weight.shape[:-1], weight.shape[-1] + 1)
    torch.save(state, run / "checkpoint.pt")
    code = main(["evaluate", "--checkpoint", str(run), "--episodes", "2"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "do not fit this version" in err and "retrain" in err and name in err


def test_short_training_improves_return_on_highway(tmp_path):
    cfg = method_config(
        "gt-ca2c",
        scenario="highway",
        num_envs=32,
        total_steps=32 * 16 * 60,
        seed=1,
        checkpoint_every=1000,
    )
    env = safecav.make("highway", num_envs=40, seed=999, shield="mask")
    untrained = tmp_path / "untrained"
    train(
        method_config(
            "gt-ca2c", scenario="highway", num_envs=32, total_steps=32 * 16, seed=1, lr=1e-12
        ),
        untrained,
        progress=False,
    )
    before = run_episodes(env, trained_policy(untrained, env), 80, progress=False).summary()
    trained = tmp_path / "trained"
    train(cfg, trained, progress=False)
    after = run_episodes(env, trained_policy(trained, env), 80, progress=False).summary()
    assert after["mean_return"] > before["mean_return"] * 1.05, (before, after)


@pytest.mark.parametrize("method", ["gt-ca2c", "fc-ca2c", "gt-cppo"])
def test_the_trained_policy_acts_as_the_model_on_whole_windows(tmp_path, method):
    """trained_policy encodes each frame once and reuses its token; its greedy actions must be
    those of the saved model run on each step's whole window of graphs, across resets."""
    from safecav.algo.runs import load_policy
    from safecav.models import GraphHistory

    run = tmp_path / "run"
    cfg = _cfg(method, total_steps=8 * 16 * 2, checkpoint_every=50)
    train(cfg, run, progress=False)
    _, agents, mcfg = load_policy(run)
    env = safecav.make("highway", num_envs=6, seed=1_000_000)
    policy = trained_policy(run, env)
    history = GraphHistory(mcfg)
    obs, info = env.reset()
    reset = torch.ones(6, dtype=torch.bool)
    gen = torch.Generator().manual_seed(0)
    ended = 0
    for step in range(60):
        history.push(obs, reset)
        with torch.no_grad():
            logits, _, _ = agent_heads(agents, agents.call("encoder", history.window()))
        safe = info["safe_actions"]
        expected = torch.where(safe, logits, torch.full_like(logits, -torch.inf)).argmax(-1)
        expected = torch.where(~safe.any(-1), env.emergency_stop, expected)
        action = policy(obs, info)
        assert torch.equal(action, expected), f"step {step}"
        if step % 7 == 3:  # other actions than the policy's, so that lanes end and restart
            action = torch.randint(0, env.num_actions, action.shape, generator=gen)
            action = torch.where(
                safe.gather(-1, action.unsqueeze(-1)).squeeze(-1), action, expected
            )
        obs, _, _, _, _, info = env.step(action)
        reset = torch.zeros(6, dtype=torch.bool)
        if "final_index" in info:
            reset[info["final_index"]] = True
            ended += len(info["final_index"])
    assert ended > 0


def test_a_checkpoint_with_graphs_at_the_models_slot_counts_resumes_exactly(tmp_path):
    """Checkpoints of earlier versions hold the frame history at the model's slot counts (19
    nodes; the scene's own are 8 on highway): resuming one ends where an uninterrupted run
    does."""
    from safecav.algo.config import model_config

    whole = train(_cfg(), tmp_path / "whole", progress=False)
    train(_cfg(), tmp_path / "split", progress=False, stop_after_cycles=2)
    path = tmp_path / "split" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    full = model_config(_cfg(), int(state["num_actions"]), int(state["num_agents"]))
    n = int(state["graphs"]["ring"]["x"].shape[-2])
    assert n < full.num_nodes
    slots = torch.tensor([*range(5), *(full.max_vehicles + i for i in range(n - 5))])

    def pad(g):  # the same graphs with the padding slots written out
        shape = (*g["x"].shape[:-2], full.num_nodes)
        x = g["x"].new_zeros(*shape, g["x"].shape[-1])
        adj = g["adj"].new_zeros(*shape, full.num_nodes)
        mask = g["mask"].new_zeros(shape)
        x[..., slots, :] = g["x"]
        adj[..., slots.unsqueeze(-1), slots] = g["adj"]
        mask[..., slots] = g["mask"]
        return {"x": x, "adj": adj, "mask": mask}

    state["graphs"]["ring"] = pad(state["graphs"]["ring"])
    state["graphs"]["latest"] = pad(state["graphs"]["latest"])
    torch.save(state, path)
    resumed = train(_cfg(), tmp_path / "split", resume=True, progress=False)
    for a, b in zip(whole.agents.stacked, resumed.agents.stacked, strict=True):
        assert torch.equal(a, b)
    assert _rows(tmp_path / "whole") == _rows(tmp_path / "split")


def test_a_policy_trained_with_held_decisions_holds_them_when_it_is_tested(tmp_path):
    run = tmp_path / "held"
    train(_cfg("gt-cppo", hold=3, total_steps=8 * 16), run, progress=False)
    env = safecav.make("highway", num_envs=4, seed=1_000_000)
    policy = trained_policy(run, env, greedy=False)  # sampled: decisions that differ
    obs, info = env.reset()
    since = torch.zeros(4, env.num_agents, dtype=torch.long)  # steps since the last decision
    previous = None
    changes = 0
    for _ in range(40):
        action = policy(obs, info)
        if previous is not None:
            safe = info["safe_actions"]
            k = safe.shape[-1]
            kept_safe = safe.gather(-1, previous.clamp(max=k - 1).unsqueeze(-1)).squeeze(-1)
            due = (since >= 3) | ~kept_safe | (previous >= k)
            assert bool((action == previous)[~due].all())
            changes += int((action != previous).sum())
            since = torch.where(due, 1, since + 1)  # a decision exactly where one was due
        else:
            since[:] = 1
        previous = action
        obs, _, _, _, _, info = env.step(action)
        if "final_index" in info:
            since[info["final_index"]] = 3  # a new episode decides at once
            previous[info["final_index"]] = env.emergency_stop
    assert changes > 0
