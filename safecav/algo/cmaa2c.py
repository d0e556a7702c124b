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

from dataclasses import dataclass, field
from typing import Any

import torch

import safecav
from safecav.algo.consensus import GradientTracker, uniform_weights
from safecav.algo.dual import DualVariable
from safecav.compiling import compile_static
from safecav.config import ConfigError, require
from safecav.models import (
    GraphHistory,
    ModelConfig,
    PerAgent,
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
from safecav.safety import SHIELD_PRESETS
from safecav.scenarios import SCENARIO_NAMES
from safecav.sim.features import EGO

ZETA_DEFAULT = 10.0
"""Default lower bound of the normalised discounted mean distance [m] with the shield on. At
the shielded intersection (3 seeds, docs/benchmarks.md "Constraint: does it constrain?
(intersection)") 10 m does not bind and 15 m binds and costs return; on the shielded highway
10 m binds late in a 30-minute run (a platoon follower keeps less) and costs 19% of the test
return against lambda held at 0 (learning section); colliding episodes keep 9-11.5 m
("Cost levels")."""

ZETA_COLLISION = 0.01
"""zeta of the unshielded preset gt-ca2c-noss: an upper bound on the discounted collision
probability (constraint_form "collision"). Measured on highway, 3 seeds: it binds and its
greedy policies are collision-free in 596 of 600 test episodes, against 400 with lambda held
at 0 and 200 with the distance bound of 15 m (docs/benchmarks.md, "Constraint: does it
constrain? (highway)")."""

GAMMA_C_COLLISION = 0.97
"""Cost discount of gt-ca2c-noss: 33 decision steps (3.3 s at 0.1 s per step), about the time
a CAV at highway speed needs to brake to a stop, so that the collision ahead is seen early
enough to avoid it (gamma_c = 0.9 looks 1 s ahead)."""

DUAL_LR_COLLISION = 1.0
"""Dual step of gt-ca2c-noss [lambda per unit of probability per cycle]: violations are of
order 0.1 (not metres), so 0.01 would need thousands of cycles to bind."""

TEST_SEED_BASE = 1_000_000
"""First test seed: training seeds lie in [0, TEST_SEED_BASE), evaluation of a trained policy
in [TEST_SEED_BASE, ...), so no test episode (keyed by seed, lane, episode) was seen in
training."""

CONSTRAINT_FORMS = ("mean", "paper", "collision")
"""Forms of J^C (see the module doc): distance lower bounds ("mean", "paper") or the
collision-probability upper bound ("collision")."""

METHODS: dict[str, dict[str, Any]] = {
    "gt-ca2c": {"encoder": "gt", "shield": "mask"},
    "fc-ca2c": {"encoder": "fc", "shield": "mask"},
    "gt-ca2c-noss": {
        "encoder": "gt",
        "shield": "off",
        "constraint_form": "collision",
        "zeta": ZETA_COLLISION,
        "gamma_c": GAMMA_C_COLLISION,
        "dual_lr": DUAL_LR_COLLISION,
    },
}
"""The paper's methods, each a preset of TrainConfig, not a code path of its own."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; written to the run folder as config.json."""

    scenario: str = "highway"
    """Scenario to train on (one of safecav.SCENARIO_NAMES)."""
    method: str = "gt-ca2c"
    """Method preset (gt-ca2c, fc-ca2c, gt-ca2c-noss); sets encoder and shield."""
    encoder: str = "gt"
    """Encoder kind: "gt" GCN-Transformer or "fc" fully connected."""
    shield: str = "mask"
    """Safety shield mode during training: "mask", "filter" or "off"."""
    shield_preset: str = "safecav"
    """Shield configuration to start from (one of safecav.safety.SHIELD_PRESETS)."""
    comm: bool = True
    """Whether CAVs communicate (V2V and infrastructure)."""
    seed: int = 0
    """Seed of the environment episodes, the initial weights and the action sampling."""
    total_steps: int = 200_000
    """Environment transitions to train for (decision steps x parallel episodes) [-]."""
    num_envs: int = 64
    """B, parallel episodes."""
    rollout_steps: int = 16
    """Decision steps per training cycle (the paper trains every 16 steps)."""
    gamma_r: float = 0.99
    """Discount of the reward."""
    gamma_c: float = 0.9
    """Discount of the cost."""
    constraint_form: str = "mean"
    """J^C: "mean" normalised discounted mean distance [m], "paper" its discounted sum,
    "collision" the discounted collision probability (an upper bound; gt-ca2c-noss)."""
    zeta: float = ZETA_DEFAULT
    """Bound zeta_i of every agent's J^C_i: lower bound [m] in the distance forms, upper bound
    on the probability in (0, 1) in the "collision" form (gt-ca2c-noss: 0.01)."""
    dual_update: bool = True
    """Whether lambda follows the dual step; False holds it at 0 (the unconstrained ablation)."""
    optimizer: str = "adam"
    """How the tracked direction is applied: "adam" (per agent) or "sgd" (the paper's step)."""
    lr: float = 3e-4
    """Step size sigma of the consensus / gradient-tracking update."""
    dual_lr: float = 0.01
    """Step size rho of the dual update [lambda per unit of J^C per cycle]."""
    dual_decay: float = 0.0
    """Regularising gamma of the dual update (1 - rho gamma^tau) lambda; 0: plain projection."""
    consensus_self_weight: float = 0.5
    """Diagonal of the doubly stochastic consensus matrix W (rest shared evenly)."""
    epsilon_start: float = 0.2
    """Epsilon-greedy exploration over the safe set at the start."""
    epsilon_end: float = 0.02
    """Epsilon at the end of the decay."""
    epsilon_decay: float = 0.5
    """Fraction of total_steps over which epsilon decays linearly."""
    value_coef: float = 0.5
    """Weight of the critic and cost-critic losses in each agent's loss."""
    entropy_coef: float = 0.01
    """Weight of the policy entropy bonus."""
    reward_scale: float = 0.01
    """Multiplier of the reward before the critic sees it (speeds of ~20 m/s) [s/m]."""
    cost_scale: float = 0.01
    """Multiplier of the distance cost before the cost critic sees it (distances of ~10-100 m)
    [1/m]; the collision cost (0 or 1) is not scaled."""
    max_grad_norm: float = 1.0
    """Clip of each agent's tracked direction norm before the Adam step."""
    num_frames: int = 5
    """T, frames of history the encoder sees."""
    max_vehicles: int = 10
    """Vehicle slots of the model (trained on highway, runs on highway-hard)."""
    max_map_nodes: int = 9
    """Map node slots of the model."""
    checkpoint_every: int = 50
    """Training cycles between checkpoints."""
    checkpoint_minutes: float = 5.0
    """Wall time [min] after which the next finished cycle is checkpointed, whatever
    `checkpoint_every` says, so that a crash loses at most a few minutes."""
    threads: int = 0
    """torch CPU threads (0: the process's current count, torch's default of every core unless
    the caller set it; config.json records the count used). Training gives the same result
    bit for bit with any thread count (tests/test_train.py); 1 is faster when other processes
    load the cores."""
    device: str = "cpu"
    """Torch device."""
    model: dict[str, Any] = field(default_factory=dict)
    """Extra ModelConfig fields (e.g. {"gcn_hidden": 64})."""
    env: dict[str, Any] = field(default_factory=dict)
    """Extra safecav.make overrides (scenario, world and shield config keys)."""

    @property
    def upper_bound(self) -> bool:
        """Whether the constraint is J^C <= zeta (the collision form), not J^C >= zeta."""
        return self.constraint_form == "collision"

    def validate(self) -> None:
        require(self.scenario in SCENARIO_NAMES, "scenario", f"one of {', '.join(SCENARIO_NAMES)}")
        require(self.method in METHODS, "method", f"one of {', '.join(METHODS)}")
        require(self.encoder in ("gt", "fc"), "encoder", "gt or fc")
        require(self.shield in ("mask", "filter", "off"), "shield", "mask, filter or off")
        require(
            self.shield_preset in SHIELD_PRESETS,
            "shield_preset",
            f"one of {', '.join(SHIELD_PRESETS)}",
        )
        require(isinstance(self.env, dict), "env", "a dict of safecav.make overrides")
        taken = sorted(set(self.env) & _MAKE_ARGUMENTS)
        require(not taken, "env", f"{taken} are TrainConfig fields, not env overrides")
        require(self.total_steps >= 1 and self.num_envs >= 1, "total_steps", "positive")
        require(self.rollout_steps >= 1, "rollout_steps", "at least 1")
        require(
            isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1,
            "checkpoint_every",
            f"a positive number of cycles, got {self.checkpoint_every!r}",
        )
        require(
            self.checkpoint_minutes > 0,
            "checkpoint_minutes",
            f"a positive wall time [min], got {self.checkpoint_minutes!r}",
        )
        require(
            isinstance(self.threads, int) and self.threads >= 0,
            "threads",
            f"a number of torch threads >= 1 (0: the current count), got {self.threads!r}",
        )
        for name in ("gamma_r", "gamma_c"):
            require(0.0 <= getattr(self, name) < 1.0, name, "in [0, 1)")
        for name in ("epsilon_start", "epsilon_end", "epsilon_decay", "consensus_self_weight"):
            require(0.0 <= getattr(self, name) <= 1.0, name, "in [0, 1]")
        require(self.lr > 0 and self.dual_lr > 0, "lr", "learning rates must be positive")
        require(
            self.constraint_form in CONSTRAINT_FORMS,
            "constraint_form",
            f"one of {', '.join(CONSTRAINT_FORMS)}, got {self.constraint_form!r}",
        )
        if self.upper_bound:
            require(
                0.0 < self.zeta < 1.0,
                "zeta",
                f"a probability in (0, 1) with constraint_form='collision', got {self.zeta}",
            )
        require(
            self.optimizer in ("adam", "sgd"), "optimizer", f"adam or sgd, got {self.optimizer!r}"
        )
        require(isinstance(self.dual_update, bool), "dual_update", "true or false")
        require(
            0 <= self.seed < TEST_SEED_BASE,
            "seed",
            f"a training seed in [0, {TEST_SEED_BASE}) (seeds from {TEST_SEED_BASE} on are "
            f"test seeds), got {self.seed}",
        )
        require(self.checkpoint_every >= 1, "checkpoint_every", "at least 1")


_MAKE_ARGUMENTS = {"name", "num_envs", "seed", "comm", "device", "shield", "shield_preset"}
"""Arguments of safecav.make that the Trainer sets from TrainConfig fields (not from `env`)."""


def method_config(method: str, **overrides: Any) -> TrainConfig:
    """The preset of `method` with `overrides` (unknown keys are an error listing valid ones)."""
    from safecav.config import replace_checked

    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    return replace_checked(TrainConfig(method=method, **METHODS[method]), **overrides)


def model_config(cfg: TrainConfig, num_actions: int) -> ModelConfig:
    from safecav.config import replace_checked

    base = ModelConfig(
        kind=cfg.encoder,
        num_frames=cfg.num_frames,
        num_actions=num_actions,
        max_vehicles=cfg.max_vehicles,
        max_map_nodes=cfg.max_map_nodes,
        fc_frames=0,  # FC sees all num_frames, the window GT sees (fair ablation)
    )
    return replace_checked(base, **cfg.model).validate()


def n_step_returns(
    rewards: torch.Tensor,  # [S, B, A]
    dones: torch.Tensor,  # [S, B] bool, episode ended after step s
    truncated: torch.Tensor,  # [S, B] bool, ended by the horizon
    values: torch.Tensor,  # [S, B, A] value of each step's state
    bootstrap: torch.Tensor,  # [B, A] value of the state after the last step
    gamma: float,
) -> torch.Tensor:
    """Discounted n-step returns R_s = r_s + gamma R_{s+1}, cut at episode ends, [S, B, A].

    A terminated episode adds nothing after its end; a truncated one bootstraps from the value
    of its last state (see module doc).
    """
    out = torch.empty_like(rewards)
    ret = bootstrap
    for s in range(rewards.shape[0] - 1, -1, -1):  # over the 16 steps of a cycle
        cut = dones[s].unsqueeze(-1)
        tail = torch.where(truncated[s].unsqueeze(-1), values[s], torch.zeros_like(ret))
        ret = rewards[s] + gamma * torch.where(cut, tail, ret)
        out[s] = ret
    return out


def sample_in_support(
    probs: torch.Tensor,  # [*, K] rows summing to about 1
    allowed: torch.Tensor,  # [*, K] bool, where probs may be positive
    u: torch.Tensor,  # [*] uniform in [0, 1)
) -> torch.Tensor:
    """Inverse-CDF draw [*] long that never lands outside `allowed & (probs > 0)`.

    A plain `(u > cdf).sum()` picks index K-1 whenever rounding leaves cdf[-1] < u, even if that
    action is unsafe. Here u is scaled by the row's own total and the draw is capped at the last
    index of the support, so every row with some support returns an action in it; a row without
    (no safe action) returns its last allowed index or 0, which the caller overrides.
    """
    support = allowed & (probs > 0)
    p = torch.where(support, probs, torch.zeros_like(probs))
    cdf = p.cumsum(-1)
    target = u * cdf[..., -1]
    drawn = (target.unsqueeze(-1) >= cdf).sum(-1)
    k = probs.shape[-1]
    ranks = torch.arange(1, k + 1, device=probs.device)
    last = (support * ranks).amax(-1) - 1  # -1 where the support is empty
    last = torch.where(last < 0, (allowed * ranks).amax(-1).sub(1).clamp(min=0), last)
    return torch.minimum(drawn, last)


class Trainer:
    """State of one CMAA2C run; `cycle()` runs one rollout and one training update."""

    def __init__(self, cfg: TrainConfig):
        cfg.validate()
        self.cfg = cfg
        set_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.env = safecav.make(
            cfg.scenario,
            num_envs=cfg.num_envs,
            seed=cfg.seed,
            comm=cfg.comm,
            device=cfg.device,
            shield=cfg.shield,
            shield_preset=cfg.shield_preset,
            **cfg.env,
        )
        a = self.env.num_agents
        self.model_cfg = model_config(cfg, self.env.num_actions)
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
        logits, _, _ = self.agents.call("from_tokens", tokens)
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
        actions, safes, rewards, costs, dones, truncs, present = [], [], [], [], [], [], []
        episodes: list[dict[str, torch.Tensor]] = []
        interventions = 0.0
        for s in range(s_len):
            safe = self.info["safe_actions"]
            emergency = self.info.get("emergency", ~safe.any(-1))
            action = self.act(safe, emergency, eps)
            present.append(self.obs["ego"][..., EGO["alive"]] > 0.5)  # [B, A] in the scene
            obs, reward, cost, term, trunc, info = env.step(action)
            if c.upper_bound:
                cost = self._collision_cost(info, b, a)
            done = term | trunc
            if "shield" in self.info:
                interventions += float((self.info["available_actions"] & ~safe).sum())
            actions.append(action)
            safes.append(safe & ~emergency.unsqueeze(-1))
            rewards.append(reward)
            costs.append(cost)
            dones.append(done)
            truncs.append(trunc)
            if "episode" in info:
                episodes.append(info["episode"])
            self.obs, self.info = obs, info
            frame = self.graphs.push_graph(self._graph_of(obs), done)
            self.tokens.push({"tok": self._encode(frame)}, done)
            if s < s_len - 1:
                frames.append(frame)
        self.steps += s_len * b
        metrics = self._update(
            frames,
            torch.stack(actions),
            torch.stack(safes),
            torch.stack(rewards),
            torch.stack(costs),
            torch.stack(dones),
            torch.stack(truncs),
            torch.stack(present),
        )
        self.refresh_tokens()
        self.cycles += 1
        metrics.update(self._episode_metrics(episodes))
        metrics["charts/epsilon"] = eps
        metrics["charts/shield_interventions"] = interventions / (s_len * b * a)
        return metrics

    def _update(self, frames, actions, safes, rewards, costs, dones, truncs, present):
        """Losses, gradient tracking then the consensus step, dual step; metrics of the update.

        `present` [S, B, A] bool: the agent's vehicle was in the scene when it decided; agents
        that had left are masked out of every loss and of J^C.
        """
        c = self.cfg
        s_len, b, a = actions.shape
        t = c.num_frames
        # Step s's window = frames[s .. s + T - 1], cut where the episode before step s ended.
        step_resets = torch.zeros(s_len, b, dtype=torch.bool, device=actions.device)
        step_resets[1:] = dones[:-1]
        index = window_index(step_resets, t)  # [S, B, T]
        stacked = Graph(*(torch.stack(parts) for parts in zip(*frames, strict=True)))  # [L, B, A..]
        tokens = self.agents.call(
            "encoder.encode_frames", self._input(stacked), agent_dim=2
        )  # [L, B, A, D]
        windows = gather_windows(tokens, index)  # [S, B, A, T, D]
        flat = windows.reshape(s_len * b, a, t, -1)
        logits, values, cost_values = self.agents.call("from_tokens", flat)
        logits = logits.view(s_len, b, a, -1)
        values, cost_values = values.view(s_len, b, a), cost_values.view(s_len, b, a)
        mean_form = c.constraint_form == "mean"
        upper = c.upper_bound
        # J^C per unit of the discounted cost sum: 1 - gamma_c for the normalised mean [m].
        cost_norm = (1.0 - c.gamma_c) if mean_form else 1.0
        cost_weight = cost_norm / (1.0 - c.gamma_r) if mean_form else 1.0
        cost_scale = 1.0 if upper else c.cost_scale
        # the sign of the constraint's term: lower bounds reward more J^C, upper bounds less
        cost_weight = -cost_weight if upper else cost_weight
        here = present.to(values.dtype)  # [S, B, A]
        n_here = here.sum((0, 1)).clamp(min=1.0)  # per agent
        with torch.no_grad():
            _, boot_v, boot_c = self.agents.call("from_tokens", self.tokens.window()["tok"])
            ret_r = n_step_returns(
                rewards * c.reward_scale, dones, truncs, values.detach(), boot_v, c.gamma_r
            )
            ret_c = n_step_returns(
                costs * cost_scale, dones, truncs, cost_values.detach(), boot_c, c.gamma_c
            )
            lam = self.dual.value.to(actions.device)  # [A]
            # ascend J^R + lam (J^C - zeta) (lower bound) or J^R - lam (J^C - zeta) (upper)
            adv = (ret_r - values) + lam * cost_weight * (ret_c - cost_values)
            valid = safes.any(-1) & present  # emergency stops are not the policy's choice
            mean = adv[valid].mean() if valid.any() else adv.mean()
            std = adv[valid].std() if valid.sum() > 1 else adv.new_tensor(1.0)
            adv = (adv - mean) / (std + 1e-8)
        dist = masked_distribution(logits, safes, 0.0)
        logp = dist.log_prob(actions.clamp(max=logits.shape[-1] - 1))
        w = valid.to(logp.dtype)
        n_valid = w.sum((0, 1)).clamp(min=1.0)  # per agent
        actor = -((logp * adv * w).sum((0, 1)) / n_valid)  # [A]
        entropy = (dist.entropy() * w).sum((0, 1)) / n_valid
        critic = (((ret_r - values) ** 2) * here).sum((0, 1)) / n_here
        cost_critic = (((ret_c - cost_values) ** 2) * here).sum((0, 1)) / n_here
        loss = actor - c.entropy_coef * entropy + c.value_coef * (critic + cost_critic)
        grads = torch.autograd.grad(loss.sum(), list(self.agents.stacked))
        new_grad = torch.cat([g.reshape(a, -1) for g in grads], dim=1)  # [A, P]
        # Track, then step: vartheta <- W vartheta + g - g_old; theta <- W theta - sigma vartheta.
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
        # Dual step from each agent's measured J^C_i over the states where it was in the scene.
        measured = cost_norm * ((ret_c / cost_scale) * here).sum((0, 1)) / n_here  # [A]
        if c.dual_update:
            lam = self.dual.update(measured)
        return {
            "losses/actor": float(actor.mean().detach()),
            "losses/critic": float(critic.mean().detach()),
            "losses/cost_critic": float(cost_critic.mean().detach()),
            "losses/entropy": float(entropy.mean().detach()),
            "charts/cost_return": float(measured.mean()),
            "charts/constraint_violation": float(
                self.dual.shortfall(measured).clamp(min=0.0).mean()
            ),
            "charts/lambda": float(lam.mean()),
            "charts/step_reward": float(rewards.mean()),
            "charts/step_cost": float(costs[present].mean()) if present.any() else float("nan"),
            "consensus/param_spread": self.agents.spread(),
        }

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
