"""Scenario snapshots of the harness (the paper's Figs. 1 and 3): the initial scene, the end of
a collision-free episode of the learned policy and of a colliding one without the shield, drawn
by safecav/viz/scene.py."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from safecav.algo.runs import read_config
from safecav.envs.factory import make
from safecav.policies import make_policy
from safecav.viz.scene import save_png, save_state_png


def _find_episode(env, policy, want_collision: bool, max_steps: int):
    """(terminal state of the first episode that ends with / without a CAV collision, time)
    or None within `max_steps` steps of all lanes."""
    obs, info = env.reset()
    for _ in range(max_steps):
        obs, _, _, _, _, info = env.step(policy(obs, info))
        if "final_index" not in info:
            continue
        collided = info["episode"]["collided"].bool().cpu()
        hits = (collided == want_collision).nonzero().flatten()
        if hits.numel():
            row = hits[:1].to(info["final_index"].device)
            return info["final_state"].select(row)
    return None


def scenario_snapshots(spec: dict[str, Any], root: Path, folder: Path) -> dict[str, Any]:
    """Initial scene; end of a collision-free episode of the learned policy (with its shield);
    end of a colliding episode of the unshielded one. Returns name -> file (None: not found)."""
    scenario, seed, n = spec["scenario"], spec["seed"], spec["num_envs"]
    files: dict[str, Any] = {}
    env = make(scenario, num_envs=1, seed=seed, shield="mask", **spec["env"])
    env.reset()
    title = f"{scenario}: initial scene (test seed {seed})"
    files["initial"] = str(save_png(env, folder / "initial.png", title=title).relative_to(root))
    cases = [("success", spec["learned"], False)]
    if spec["unshielded"]:
        cases.append(("failure", spec["unshielded"], True))
    for name, run, collide in cases:
        cfg = read_config(root / run)
        env = make(scenario, num_envs=n, seed=seed, comm=cfg.comm, shield=cfg.shield, **spec["env"])
        policy = make_policy(None, env, seed, checkpoint=root / run)
        with torch.no_grad():
            state = _find_episode(env, policy, collide, 2 * env.config.horizon_steps)
        if state is None:
            files[name] = None
            continue
        outcome = "CAV collision" if collide else "collision-free end"
        shield = "no shield" if cfg.shield == "off" else f"{cfg.shield} shield"
        t = float(state.time[0])
        title = f"{scenario}: {cfg.method} ({shield}), {outcome} at t = {t:.1f} s"
        path = save_state_png(env, state, folder / f"{name}.png", title=title)
        files[name] = str(path.relative_to(root))
    return files


__all__ = ["scenario_snapshots"]
