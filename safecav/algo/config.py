"""What a training run depends on: `TrainConfig`, the paper's method presets and the model
config a run builds (the algorithm itself is in safecav/algo/trainer.py)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from safecav.config import ConfigError, replace_checked, require
from safecav.models import ModelConfig
from safecav.protocol import TEST_SEED_BASE, VALIDATION_SEED_BASE
from safecav.safety import SHIELD_MODES, SHIELD_PRESETS
from safecav.scenarios import scenario_names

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


HOLD_RELEASES = ("unsafe", "safe-set")
"""When a held decision ends early (safecav/algo/hold.py): "unsafe" once its action leaves the
shield's safe set, "safe-set" also when the safe set changes in any way (an action becomes
safe or stops being safe: the moment to go at a junction)."""

UPDATES = ("a2c", "ppo")
"""Policy updates: "a2c" one step per cycle on n-step returns (the paper's CMAA2C), "ppo" the
clipped surrogate on GAE advantages over several epochs of minibatches (gt-cppo)."""

DUAL_SCALINGS = ("paper", "normalised")
"""How the dual term enters the advantage: "paper" A^R + lambda w A^C (w the constraint form's
weight, 10 for the mean distance), "normalised" (A^R + lambda A^C) / (1 + lambda) with both
advantages standardised first, so that lambda trades the two at any scale and never swamps the
reward (OmniSafe's PPO-Lagrangian)."""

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
    "gt-cppo": {
        "encoder": "gt",
        "shield": "mask",
        "update": "ppo",
        "rollout_steps": 32,
        "hold": 4,
        "value_norm": True,
        "agent_id": True,
        "central_critic": True,
        "dual_scaling": "normalised",
        "epsilon_start": 0.05,
        "epsilon_end": 0.0,
        "epsilon_decay": 0.25,
    },
}
METHODS["fc-cppo"] = {**METHODS["gt-cppo"], "encoder": "fc"}
"""The methods, each a preset of TrainConfig, not a code path of its own: the paper's three and
gt-cppo, the improved learner (same encoder, shield, constraint and consensus; a PPO update,
value normalisation, agent roles, a centralised critic, a normalised dual term and exploration
that ends; docs/benchmarks/ablation.md measures each), and fc-cppo, the same learner on the FC
encoder."""

METHOD_SCENARIO_SETTINGS: dict[str, dict[str, dict[str, Any]]] = {
    method: {"intersection": {"hold_release": "safe-set"}} for method in ("gt-cppo", "fc-cppo")
}
"""Settings of a method preset on one training scenario, over METHODS (a task's own
hyperparameters, as BenchMARL keeps per task), each chosen on validation episodes, never on
test episodes. gt-cppo at the intersection ends a held decision also when the safe set
changes, the moment to go at a junction; on highway the safe set changes nearly every step and
the release loses (150,000 transitions, 3 seeds, validation episodes: intersection 3078
against 3006, highway 4481 against 4587; docs/benchmarks/ablation.md)."""

PAPER_METHODS = ("gt-ca2c", "fc-ca2c", "gt-ca2c-noss")
"""The methods of the paper's tables (the harness's default rows)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; written to the run folder as config.json."""

    scenario: str = "highway"
    """Scenario to train on (one of safecav.SCENARIO_NAMES)."""
    method: str = "gt-ca2c"
    """Method preset (one of METHODS); sets encoder, shield and the learner's choices."""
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
    update: str = "a2c"
    """Policy update (one of UPDATES): "a2c" the paper's, "ppo" clipped surrogate with GAE."""
    ppo_epochs: int = 4
    """update="ppo": passes over each cycle's rollout."""
    minibatches: int = 4
    """update="ppo": minibatches per pass, split over the parallel episodes (a multiple of
    nothing: num_envs is divided as evenly as it goes). Each is one consensus step."""
    clip_ratio: float = 0.2
    """update="ppo": the surrogate's clip of the probability ratio, 1 +- clip_ratio."""
    gae_lambda: float = 0.95
    """update="ppo": lambda of the generalised advantage estimates of reward and cost."""
    value_norm: bool = False
    """Whether the critics learn standardised return targets (safecav/algo/value_norm.py)."""
    agent_id: bool = False
    """Whether the heads see a one-hot of the agent's index (ModelConfig.agent_ids)."""
    central_critic: bool = False
    """Whether the critics see the team's mean embedding (ModelConfig.central_critic)."""
    dual_scaling: str = "paper"
    """How lambda weighs the cost advantage (one of DUAL_SCALINGS)."""
    hold: int = 1
    """Simulator steps each decision is held for (1: a decision every step, the paper's). The
    shield still checks every step: a held action that is no longer safe is decided anew
    (safecav/algo/hold.py). Only decisions enter the policy loss; the trained policy holds
    its decisions the same way when it is evaluated."""
    hold_release: str = "unsafe"
    """When a held decision ends before its time (one of HOLD_RELEASES)."""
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
    validate_every: int = 0
    """Training cycles between validations (0: none): the policy at a checkpoint drives
    `validate_episodes` greedy episodes of the run's validation seed (safecav.protocol), a row
    of validation.csv records them, and the best so far (highest collision-free rate, then
    mean return) is kept as best.pt. Training itself is the same with or without."""
    validate_episodes: int = 100
    """Episodes of each validation [-]."""
    threads: int = 0
    """torch CPU threads (0: the process's current count, torch's default of every core unless
    the caller set it; config.json records the count used). Training gives the same result
    bit for bit with any thread count (tests/experiments/test_train.py); 1 is faster when
    other processes load the cores."""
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
        names = scenario_names()
        require(self.scenario in names, "scenario", f"one of {', '.join(names)}")
        require(self.method in METHODS, "method", f"one of {', '.join(METHODS)}")
        require(self.encoder in ("gt", "fc"), "encoder", "gt or fc")
        require(self.shield in SHIELD_MODES, "shield", f"one of {', '.join(SHIELD_MODES)}")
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
            self.update in UPDATES, "update", f"one of {', '.join(UPDATES)}, got {self.update!r}"
        )
        require(
            self.dual_scaling in DUAL_SCALINGS,
            "dual_scaling",
            f"one of {', '.join(DUAL_SCALINGS)}, got {self.dual_scaling!r}",
        )
        require(
            self.hold_release in HOLD_RELEASES,
            "hold_release",
            f"one of {', '.join(HOLD_RELEASES)}, got {self.hold_release!r}",
        )
        for name in ("value_norm", "agent_id", "central_critic"):
            require(isinstance(getattr(self, name), bool), name, "true or false")
        for name in ("ppo_epochs", "minibatches", "hold"):
            value = getattr(self, name)
            require(
                isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                name,
                f"a positive integer, got {value!r}",
            )
        require(
            self.update != "ppo" or self.minibatches <= self.num_envs,
            "minibatches",
            f"at most num_envs={self.num_envs} (each holds whole episodes), got {self.minibatches}",
        )
        require(0.0 < self.clip_ratio < 1.0, "clip_ratio", f"in (0, 1), got {self.clip_ratio!r}")
        require(0.0 <= self.gae_lambda <= 1.0, "gae_lambda", f"in [0, 1], got {self.gae_lambda!r}")
        require(
            0 <= self.seed < VALIDATION_SEED_BASE,
            "seed",
            f"a training seed in [0, {VALIDATION_SEED_BASE}) (seeds from "
            f"{VALIDATION_SEED_BASE} choose checkpoints, from {TEST_SEED_BASE} on are test "
            "seeds), "
            f"got {self.seed}",
        )
        require(
            isinstance(self.validate_every, int) and self.validate_every >= 0,
            "validate_every",
            f"a number of cycles >= 0 (0: no validation), got {self.validate_every!r}",
        )
        require(
            isinstance(self.validate_episodes, int) and self.validate_episodes >= 1,
            "validate_episodes",
            f"a positive number of episodes, got {self.validate_episodes!r}",
        )
        require(self.checkpoint_every >= 1, "checkpoint_every", "at least 1")


RESULT_NEUTRAL_FIELDS = frozenset(
    {"threads", "checkpoint_every", "checkpoint_minutes", "validate_every", "validate_episodes"}
)
"""TrainConfig fields that change how a run is carried out (its speed, how often it is saved
or validated), never its training: a run may be resumed, and a harness result reused, when
only they differ."""

_MAKE_ARGUMENTS = {"name", "num_envs", "seed", "comm", "device", "shield", "shield_preset"}
"""Arguments of safecav.make that the Trainer sets from TrainConfig fields (not from `env`)."""


def method_config(method: str, **overrides: Any) -> TrainConfig:
    """The preset of `method` on `overrides["scenario"]` (TrainConfig's default scenario
    without one): METHODS, then its METHOD_SCENARIO_SETTINGS there, then `overrides`
    (unknown keys are an error listing valid ones)."""
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    scenario = overrides.get("scenario", TrainConfig.scenario)
    preset = {**METHODS[method], **METHOD_SCENARIO_SETTINGS.get(method, {}).get(scenario, {})}
    return replace_checked(TrainConfig(method=method, **preset), **overrides)


def model_config(cfg: TrainConfig, num_actions: int, num_agents: int) -> ModelConfig:
    """The ModelConfig of a run of `cfg` on an env with `num_actions` actions and
    `num_agents` CAVs (the role one-hot's width with agent_id)."""
    base = ModelConfig(
        kind=cfg.encoder,
        num_frames=cfg.num_frames,
        num_actions=num_actions,
        max_vehicles=cfg.max_vehicles,
        max_map_nodes=cfg.max_map_nodes,
        fc_frames=0,  # FC sees all num_frames, the window GT sees (fair ablation)
        agent_ids=num_agents if cfg.agent_id else 0,
        central_critic=cfg.central_critic,
    )
    return replace_checked(base, **cfg.model).validate()
