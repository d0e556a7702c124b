"""Constrained multi-agent advantage actor-critic (CMAA2C), the paper's Algorithms 1-3.

Read top to bottom: config -> setup -> rollout of `rollout_steps` decisions over B parallel
episodes (policy renormalised over the shield's safe set, epsilon-greedy) -> n-step returns for
reward and cost -> per-agent losses -> gradient tracking, then the consensus step -> projected
dual step.

Each agent i owns one network (encoder + actor + critic + cost critic), its parameters stacked
with the other agents' (`PerAgent`), a gradient tracker vartheta_i and a dual lambda_i >= 0.
The cost is a distance with a lower-bound constraint J^C_i >= zeta_i (docs/design.md, "Sign
note"), so the policy ascends J^R + lambda (J^C - zeta) and lambda grows while the constraint
is violated.

The constraint (`constraint_form`). The paper compares zeta = 10 with the discounted *sum*
of distances, which with gamma_c = 0.9 is about ten times the distance and so never binds in
these scenes (measured J^C of 57-115 against zeta = 10). The default form "mean" measures the
normalised discounted mean J^C = (1 - gamma_c) E[sum_t gamma_c^t c_t] over the visited states
of agents still in the scene, so that zeta is a distance [m], and weighs the objectives as
normalised means too: the advantage is A^R + lambda (1 - gamma_c) / (1 - gamma_r) A^C, so
lambda is the team speed [m/s] traded for one metre of discounted mean distance. "paper"
keeps the literal form (J^C the discounted sum, advantage A^R + lambda A^C).
"collision" replaces the distance by what a distance bound cannot see (docs/benchmarks.md,
"Cost levels": calm states dominate the mean distance, and a collision only removes an
episode's last states from it): the cost of agent i is 1 at the step its vehicle collides and
0 otherwise, J^C_i = E[sum_t gamma_c^t c_t] over its visited states is the discounted
probability that it collides from there (at most one collision per episode, so J^C is in
[0, 1]), and the constraint is an upper bound J^C_i <= zeta_i, zeta a probability: the policy
ascends J^R - lambda (J^C - zeta), advantage A^R - lambda A^C, and lambda grows while
J^C > zeta. This is the indicator cost of Safety Gym and OmniSafe, and the preset of
gt-ca2c-noss (the distance bound did not lower its collisions; docs/benchmarks.md).

Safe Dec-PG (Lu et al.) as the paper writes it, in the order track, then step: with g_i the
newest gradient of agent i's loss (at the parameters that collected this cycle's data),
  vartheta_i <- sum_j W_ij vartheta_j + g_i - g_i(previous cycle),
  theta_i    <- sum_j W_ij theta_j - sigma vartheta_i,
so the first cycle already steps along g (vartheta starts from 0, g(previous) = 0) and the
agents' mean of vartheta equals the mean of their latest gradients after every cycle.

gt-cppo (docs/design.md, "gt-cppo") is this loop with other settings, not another loop:
update="ppo" replaces the one policy-gradient step by the clipped surrogate on GAE advantages,
over ppo_epochs passes of minibatches of whole episodes, each minibatch one track-then-step
(`_apply`); value_norm, agent_id, central_critic, dual_scaling and hold change the targets,
the heads' inputs, the advantage and which steps are decisions (`_targets`, `_losses`,
safecav/algo/hold.py).

Deviations, each for a stated reason:
- The whole per-agent network (shared encoder and all three heads) is the consensus variable
  theta_i: the critics sit on the same encoder as the actor, so their gradients cannot be kept
  apart without doubling the encoder. Gradient tracking then runs on the summed loss.
- `optimizer="adam"` (default) applies the tracked direction vartheta_i (norm-clipped)
  through one Adam per agent after the mixing W theta, instead of the plain step
  -sigma vartheta_i (`optimizer="sgd"`, the paper's): at the same budget Adam learned faster
  and the plain step diverged at lr 0.5 (docs/benchmarks.md, "CMAA2C constraint, optimizer
  and baselines: measured by hand").
- A truncated episode (horizon) bootstraps from the value of its last state before the reset
  instead of its final state's value: the final window would need a second history.
- Agents whose vehicle has left the scene (ego feature `alive` 0 when they decided) are
  masked out of every loss and of J^C. The reward is the env's (a CAV that left keeps its
  exit speed in the team mean until the episode ends), so that training optimises exactly
  the return evaluation reports.
"""

from __future__ import annotations

from typing import Any

import torch

from safecav.algo.buffer import Rollout
from safecav.algo.config import TrainConfig, model_config
from safecav.algo.consensus import GradientTracker, uniform_weights
from safecav.algo.dual import DualVariable, lagrangian_advantage
from safecav.algo.hold import DecisionHold
from safecav.algo.returns import gae, n_step_returns, sample_in_support
from safecav.algo.value_norm import IdentityNorm, ValueNorm
from safecav.compiling import compile_static
from safecav.envs.factory import make
from safecav.models import (
    GraphHistory,
    PerAgent,
    agent_outputs,
    build_graph,
    build_model,
    encoder_input,
    gather_windows,
    graph_config,
    masked_distribution,
    masked_log_probs,
    window_index,
)
from safecav.models.graph import Graph
from safecav.models.history import FrameStack
from safecav.runtime import set_threads
from safecav.sim.features import EGO


def run_env(cfg: TrainConfig, num_envs: int, seed: int):
    """An env of the run `cfg` (its scenario, comm, shield and settings) with `num_envs`
    lanes of episode seed `seed`: its training env, or the env that validates it."""
    return make(
        cfg.scenario,
        num_envs=num_envs,
        seed=seed,
        comm=cfg.comm,
        device=cfg.device,
        shield=cfg.shield,
        shield_preset=cfg.shield_preset,
        **cfg.env,
    )


class Trainer:
    """State of one CMAA2C run; `cycle()` runs one rollout and one training update."""

    def __init__(self, cfg: TrainConfig):
        cfg.validate()
        self.cfg = cfg
        set_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.env = run_env(cfg, cfg.num_envs, cfg.seed)
        a = self.env.num_agents
        self.model_cfg = model_config(cfg, self.env.num_actions, a)
        self.agents = PerAgent(build_model(self.model_cfg), a).to(cfg.device)
        self.optimizer = (
            torch.optim.Adam(list(self.agents.stacked), lr=cfg.lr)
            if cfg.optimizer == "adam"
            else torch.optim.SGD(list(self.agents.stacked), lr=cfg.lr)
        )
        self.num_params = sum(p[0].numel() for p in self.agents.stacked)
        self.tracker = GradientTracker(
            uniform_weights(a, cfg.consensus_self_weight), self.num_params
        )
        self.dual = DualVariable(a, cfg.zeta, cfg.dual_lr, cfg.dual_decay, upper=cfg.upper_bound)
        self.hold = DecisionHold(cfg.hold, cfg.num_envs, a, cfg.device, cfg.hold_release)
        self.reward_norm = ValueNorm() if cfg.value_norm else IdentityNorm()
        self.cost_norm = ValueNorm() if cfg.value_norm else IdentityNorm()
        self.gen = torch.Generator(device=cfg.device).manual_seed(cfg.seed)
        self.tokens = FrameStack(cfg.num_frames, frame_dim=2)
        self._frame_tokens = self._tokens_of
        self._graph_of = self._build_graph
        self._draw_fn = self._draw
        self.acting_compiled = False
        if self.env.compiled:
            self.compile_acting()
        self.steps = 0  # environment transitions so far
        self.cycles = 0
        obs, info = self.env.reset()
        self.graphs = GraphHistory(graph_config(self.model_cfg, obs))
        self._start(obs, info)

    # --- acting ----------------------------------------------------------------------------
    def _start(self, obs: dict[str, torch.Tensor], info: dict[str, Any]) -> None:
        self.obs, self.info = obs, info
        every_lane = torch.ones(self.cfg.num_envs, dtype=torch.bool, device=self.cfg.device)
        frame = self.graphs.push_graph(self._graph_of(obs), every_lane)
        self.tokens.push({"tok": self._encode(frame)}, every_lane)

    def _input(self, graph: Graph) -> Graph:
        return encoder_input(self.model_cfg, graph)

    def compile_acting(self) -> None:
        """Compile the per-step work (the graph of the new frame, its tokens, the logits and
        the draw) for its fixed shapes; done with the compiled env. The update stays eager: its
        time is in matmuls (docs/benchmarks.md, "Where a training cycle spends its time")."""
        self._draw_fn = compile_static(self._draw)
        self._graph_of = compile_static(self._build_graph)
        self._frame_tokens = compile_static(self._tokens_of)
        self.acting_compiled = True

    def _encode(self, frame: Graph) -> torch.Tensor:
        with torch.no_grad():
            if self.acting_compiled:  # one fixed shape: the frame as built, padding slots kept
                return self._frame_tokens(frame)
            return self.agents.call("encoder.encode_frames", self._input(frame), agent_dim=1)

    def _build_graph(self, obs: dict[str, torch.Tensor]) -> Graph:
        return build_graph(obs, self.graphs.cfg)

    def _tokens_of(self, frame: Graph) -> torch.Tensor:
        return self.agents.call("encoder.encode_frames", frame, agent_dim=1)

    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.steps / max(1.0, c.epsilon_decay * c.total_steps))
        return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

    def _draw(self, tokens: torch.Tensor, safe: torch.Tensor, epsilon, u: torch.Tensor):
        """(actions [B, A] drawn by `u` from the policy over the safe set, whether every logit
        is finite); one graph when compiled (no Categorical: its checks are data-dependent)."""
        logits, _, _ = agent_outputs(self.agents, tokens)
        probs = torch.softmax(masked_log_probs(logits, safe, epsilon), dim=-1)
        return sample_in_support(probs, safe, u), logits.isfinite().all()

    def act(self, safe: torch.Tensor, emergency: torch.Tensor, epsilon: float) -> torch.Tensor:
        """Sample actions [B, A] from the policy over the safe set; emergency stop where empty."""
        tokens = self.tokens.window()["tok"]
        u = torch.rand(tokens.shape[:2], generator=self.gen, device=tokens.device)
        with torch.no_grad():
            eps = torch.tensor(epsilon, device=tokens.device)  # a tensor: no recompiling
            action, finite = self._draw_fn(tokens, safe, eps, u)
        if not bool(finite):
            c = self.cfg
            raise FloatingPointError(
                f"the policy's logits are not finite after cycle {self.cycles} "
                f"(optimizer={c.optimizer!r}, lr={c.lr}): the step size is too large"
            )
        return torch.where(emergency, self.env.emergency_stop, action)

    # --- one training cycle ----------------------------------------------------------------
    def cycle(self) -> dict[str, float]:
        """Collect `rollout_steps` decisions over all lanes, then update; returns metrics."""
        c, env = self.cfg, self.env
        s_len, b, a = c.rollout_steps, c.num_envs, env.num_agents
        eps = self.epsilon()
        start = self.graphs.window()  # Graph [B, A, T, ...]: the first T-1 frames are context
        context = [Graph(*(x[:, :, i] for x in start)) for i in range(c.num_frames - 1)]
        frames = list(context) + [Graph(*(x[:, :, -1] for x in start))]
        rollout = Rollout.empty(s_len, b, a, env.num_actions, c.device)
        rollout.frames, rollout.epsilon = frames, eps
        episodes: list[dict[str, torch.Tensor]] = []
        interventions = 0.0
        for s in range(s_len):
            safe = self.info["safe_actions"]
            emergency = self.info.get("emergency", ~safe.any(-1))
            action, decided = self.hold.apply(self.act(safe, emergency, eps), safe, emergency)
            present = self.obs["ego"][..., EGO["alive"]] > 0.5  # [B, A] in the scene
            obs, reward, cost, term, trunc, info = env.step(action)
            if c.upper_bound:
                cost = self._collision_cost(info, b, a)
            done = term | trunc
            if "shield" in self.info:
                interventions += float((self.info["available_actions"] & ~safe).sum())
            rollout.record(
                s,
                action,
                safe & ~emergency.unsqueeze(-1),
                reward,
                cost,
                done,
                trunc,
                present,
                decided,
            )
            self.hold.restart(done)
            if "episode" in info:
                episodes.append(info["episode"])
            self.obs, self.info = obs, info
            frame = self.graphs.push_graph(self._graph_of(obs), done)
            self.tokens.push({"tok": self._encode(frame)}, done)
            if s < s_len - 1:
                frames.append(frame)
        self.steps += s_len * b
        metrics = self._update(rollout)
        self.refresh_tokens()
        self.cycles += 1
        metrics.update(self._episode_metrics(episodes))
        metrics["charts/epsilon"] = eps
        metrics["charts/shield_interventions"] = interventions / (s_len * b * a)
        return metrics

    def _update(self, rollout: Rollout) -> dict[str, float]:
        """Targets, then the policy update (a2c: one step; ppo: epochs of minibatches, each a
        gradient-tracking and consensus step), then the dual step; metrics of the update.

        Agents whose vehicle had left the scene when they decided (`rollout.present` False)
        are masked out of every loss and of J^C.
        """
        c = self.cfg
        s_len, b, a = rollout.actions.shape
        # Step s's window = frames[s .. s + T - 1], cut where the episode before step s ended.
        step_resets = torch.zeros(s_len, b, dtype=torch.bool, device=rollout.actions.device)
        step_resets[1:] = rollout.dones[:-1]
        index = window_index(step_resets, c.num_frames)  # [S, B, T]
        frames = Graph(*(torch.stack(parts) for parts in zip(*rollout.frames, strict=True)))
        if c.update == "a2c":
            outputs = self._outputs(frames, index)
            targets = self._targets(rollout, outputs)
            losses = self._losses(rollout, outputs, targets, old_log_probs=None)
            self._apply(losses["total"])
        else:
            with torch.no_grad():
                outputs = self._outputs(frames, index)
                targets = self._targets(rollout, outputs)
                _, old = self._policy(outputs[0], rollout.safe, rollout.actions, rollout.epsilon)
            per = -(-b // c.minibatches)
            for _ in range(c.ppo_epochs):
                order = torch.randperm(b, generator=self.gen, device=c.device)
                for lanes in order.split(per):
                    mb = self._outputs(frames, index, lanes)
                    losses = self._losses(rollout, mb, targets, old[:, lanes], lanes)
                    self._apply(losses["total"])
        measured = targets["measured"]
        lam = self.dual.update(measured) if c.dual_update else self.dual.value
        metrics = {k: float(v.mean().detach()) for k, v in losses.items() if k != "total"}
        return {
            **metrics,
            "charts/cost_return": float(measured.mean()),
            "charts/constraint_violation": float(
                self.dual.shortfall(measured).clamp(min=0.0).mean()
            ),
            "charts/lambda": float(lam.mean()),
            "charts/step_reward": float(rollout.rewards.mean()),
            "charts/step_cost": float(rollout.costs[rollout.present].mean())
            if rollout.present.any()
            else float("nan"),
            "consensus/param_spread": self.agents.spread(),
        }

    def _outputs(self, frames: Graph, index: torch.Tensor, lanes: torch.Tensor | None = None):
        """(logits [S, b, A, K], V [S, b, A], V^C [S, b, A]) of the rollout's decisions in
        `lanes` [b] (None: every lane), from frames [L, B, A, ...] and windows `index` [S, B, T]."""
        if lanes is not None:
            frames = Graph(*(x.index_select(1, lanes) for x in frames))
            index = index.index_select(1, lanes)
        tokens = self.agents.call("encoder.encode_frames", self._input(frames), agent_dim=2)
        windows = gather_windows(tokens, index)  # [S, b, A, T, D]
        s_len, b, a = windows.shape[:3]
        logits, values, cost_values = agent_outputs(
            self.agents, windows.reshape(s_len * b, a, *windows.shape[3:])
        )
        return logits.view(s_len, b, a, -1), values.view(s_len, b, a), cost_values.view(s_len, b, a)

    def _targets(self, rollout: Rollout, outputs) -> dict[str, torch.Tensor]:
        """Advantages and critic targets of the rollout (no gradient), J^C per agent."""
        c = self.cfg
        _, values, cost_values = outputs
        mean_form = c.constraint_form == "mean"
        # J^C per unit of the discounted cost sum: 1 - gamma_c for the normalised mean [m].
        cost_norm = (1.0 - c.gamma_c) if mean_form else 1.0
        cost_weight = cost_norm / (1.0 - c.gamma_r) if mean_form else 1.0
        cost_scale = 1.0 if c.upper_bound else c.cost_scale
        # the sign of the constraint's term: lower bounds reward more J^C, upper bounds less
        cost_weight = -cost_weight if c.upper_bound else cost_weight
        here = rollout.present.to(values.dtype)  # [S, B, A]
        with torch.no_grad():
            _, boot_v, boot_c = agent_outputs(self.agents, self.tokens.window()["tok"])
            v = self.reward_norm.denormalize(values.detach())
            vc = self.cost_norm.denormalize(cost_values.detach())
            boot_v = self.reward_norm.denormalize(boot_v)
            boot_c = self.cost_norm.denormalize(boot_c)
            ends = (rollout.dones, rollout.truncated)
            rewards, costs = rollout.rewards * c.reward_scale, rollout.costs * cost_scale
            if c.update == "a2c":
                ret_r = n_step_returns(rewards, *ends, v, boot_v, c.gamma_r)
                ret_c = n_step_returns(costs, *ends, vc, boot_c, c.gamma_c)
                adv_r, adv_c = ret_r - v, ret_c - vc
            else:
                adv_r, ret_r = gae(rewards, *ends, v, boot_v, c.gamma_r, c.gae_lambda)
                adv_c, ret_c = gae(costs, *ends, vc, boot_c, c.gamma_c, c.gae_lambda)
            # the policy's own choices: not emergency stops, not the steps of a held decision
            valid = rollout.safe.any(-1) & rollout.present & rollout.decided
            lam = self.dual.value.to(values.device)  # [A]
            adv = lagrangian_advantage(adv_r, adv_c, lam, cost_weight, valid, c.dual_scaling)
            n_here = here.sum((0, 1)).clamp(min=1.0)  # per agent
            measured = cost_norm * ((ret_c / cost_scale) * here).sum((0, 1)) / n_here  # [A]
            self.reward_norm.update(ret_r[rollout.present])
            self.cost_norm.update(ret_c[rollout.present])
            return {
                "advantage": adv,
                "reward_target": self.reward_norm.normalize(ret_r),
                "cost_target": self.cost_norm.normalize(ret_c),
                "valid": valid,
                "measured": measured,
            }

    def _policy(self, logits, safe, actions, epsilon: float):
        """(distribution, log-probabilities of `actions`) of the policy over the safe set that
        the update moves: under ppo the behaviour policy itself (its epsilon mixture), so that
        the ratio starts at 1; the paper's a2c ascends the policy without the mixture (no
        importance correction). An emergency stop (action K) is scored as action K-1; its
        decision is masked out of every policy loss."""
        dist = masked_distribution(logits, safe, epsilon if self.cfg.update == "ppo" else 0.0)
        return dist, dist.log_prob(actions.clamp(max=logits.shape[-1] - 1))

    def _losses(
        self, rollout, outputs, targets, old_log_probs=None, lanes=None
    ) -> dict[str, torch.Tensor]:
        """Per-agent losses [A] over the decisions of `lanes` (None: every lane); the clipped
        surrogate where `old_log_probs` are given, else the policy gradient. `total` is what
        is descended."""
        c = self.cfg
        logits, values, cost_values = outputs

        def pick(x: torch.Tensor) -> torch.Tensor:
            return x if lanes is None else x.index_select(1, lanes)

        here = pick(rollout.present).to(values.dtype)
        safe, actions = pick(rollout.safe), pick(rollout.actions)
        dist, logp = self._policy(logits, safe, actions, rollout.epsilon)
        w = pick(targets["valid"]).to(logp.dtype)
        n_valid = w.sum((0, 1)).clamp(min=1.0)  # per agent
        n_here = here.sum((0, 1)).clamp(min=1.0)
        adv = pick(targets["advantage"])
        out = {}
        if old_log_probs is None:
            actor = -((logp * adv * w).sum((0, 1)) / n_valid)  # [A]
        else:
            ratio = (logp - old_log_probs).exp()
            clipped = ratio.clamp(1.0 - c.clip_ratio, 1.0 + c.clip_ratio)
            surrogate = torch.minimum(ratio * adv, clipped * adv)
            actor = -((surrogate * w).sum((0, 1)) / n_valid)
            out["losses/clip_fraction"] = (
                (((ratio - 1.0).abs() > c.clip_ratio) * w).sum((0, 1)) / n_valid
            ).detach()
        entropy = (dist.entropy() * w).sum((0, 1)) / n_valid
        critic = (((pick(targets["reward_target"]) - values) ** 2) * here).sum((0, 1)) / n_here
        cost_critic = (((pick(targets["cost_target"]) - cost_values) ** 2) * here).sum((0, 1))
        cost_critic = cost_critic / n_here
        total = actor - c.entropy_coef * entropy + c.value_coef * (critic + cost_critic)
        return {
            "total": total,
            "losses/actor": actor,
            "losses/critic": critic,
            "losses/cost_critic": cost_critic,
            "losses/entropy": entropy,
            **out,
        }

    def _apply(self, loss: torch.Tensor) -> None:
        """Gradient tracking, then the consensus step, then the optimizer's step:
        vartheta <- W vartheta + g - g_old; theta <- W theta - sigma vartheta."""
        c, a = self.cfg, self.env.num_agents
        grads = torch.autograd.grad(loss.sum(), list(self.agents.stacked))
        new_grad = torch.cat([g.reshape(a, -1) for g in grads], dim=1)  # [A, P]
        tracked = self.tracker.track(new_grad.detach()).to(new_grad)
        self.agents.mix_(self.tracker.weights.to(new_grad))
        if c.optimizer == "adam":
            norms = tracked.norm(dim=1, keepdim=True).clamp(min=1e-12)
            tracked = tracked * (c.max_grad_norm / norms).clamp(max=1.0)
        offset = 0
        for p in self.agents.stacked:
            n = p[0].numel()
            p.grad = tracked[:, offset : offset + n].reshape(p.shape).clone()
            offset += n
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        finite = torch.stack(
            [p.detach().reshape(a, -1).isfinite().all(1) for p in self.agents.stacked]
        )
        if not bool(finite.all()):
            bad = (~finite.all(0)).nonzero().flatten().tolist()
            raise FloatingPointError(
                f"agents {bad} have non-finite parameters after cycle {self.cycles} "
                f"(optimizer={c.optimizer!r}, lr={c.lr}): the step size is too large"
            )

    @staticmethod
    def _collision_cost(info: dict[str, Any], b: int, a: int) -> torch.Tensor:
        """The collision cost [B, A]: 1 for an agent whose vehicle collided in this step.

        A collision ends the episode, so only the lanes that just finished can hold one, and
        their final state says which agents crashed."""
        cost = torch.zeros(b, a, device=info["available_actions"].device)
        if "final_index" in info:
            crashed = info["final_state"].crashed[:, :a].to(cost.dtype)
            cost = cost.index_copy(0, info["final_index"], crashed)
        return cost

    def refresh_tokens(self) -> None:
        """Recompute the cached frame tokens with the current parameters."""
        with torch.no_grad():
            window = self.graphs.window()
            self.tokens.load(
                {"tok": self.agents.call("encoder.encode_frames", self._input(window), agent_dim=1)}
            )

    @staticmethod
    def _episode_metrics(episodes: list[dict[str, torch.Tensor]]) -> dict[str, float]:
        if not episodes:
            return {}
        collided = torch.cat([e["collided"] for e in episodes]).float()
        returns = torch.cat([e["return"] for e in episodes])
        return {
            "charts/episodes": float(collided.numel()),
            "charts/collision_free_rate": float(1.0 - collided.mean()),
            "charts/return": float(returns.mean()),
        }
