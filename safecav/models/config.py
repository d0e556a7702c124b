"""Configuration of the graph builder, the encoders and the actor / critic / cost heads."""

from __future__ import annotations

from dataclasses import dataclass

from safecav.config import require

ENCODER_KINDS = ("gt", "fc")
"""Encoder kinds: "gt" the GCN-Transformer, "fc" the paper's fully connected baseline."""


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the shapes and sizes of a policy network."""

    kind: str = "gt"
    """Encoder: "gt" (GCN-Transformer) or "fc" (fully connected baseline)."""
    num_frames: int = 5
    """T, frames of history the encoder sees (one frame per 0.1 s decision step)."""
    num_actions: int = 7
    """K, policy actions; shared intentions are one-hot over K + 1 (the emergency stop too)."""
    max_vehicles: int = 10
    """N_max, vehicles per scene (ego included), fewer are padded; no parameter depends on it."""
    max_map_nodes: int = 9
    """M_max, map node slots (lanes and the junction); fewer are padded."""
    neighbor_range: float = 50.0
    """Vehicles closer than this are joined by an edge [m]."""
    gcn_hidden: int = 32
    """Width of every GCN layer."""
    gcn_layers: int = 2
    """GCN layers applied to each frame's graph (at least 2)."""
    embed_dim: int = 64
    """Width of the per-frame token, the Transformer and the encoder output."""
    transformer_layers: int = 1
    """Transformer encoder layers over the T frame tokens."""
    transformer_heads: int = 4
    """Attention heads of each Transformer layer (must divide embed_dim)."""
    transformer_ff: int = 128
    """Feed-forward width inside each Transformer layer."""
    n_near: int = 6
    """FC baseline: nearest known vehicles kept per frame (sorted by distance, zero-padded)."""
    fc_frames: int = 0
    """FC baseline: latest frames flattened into its input, at most num_frames; 0 (default):
    all num_frames, the same history the GCN-Transformer sees."""
    fc_hidden: tuple[int, ...] = (24, 64)
    """FC baseline: widths of its hidden layers; the output layer has embed_dim units (at the
    defaults about 1.5x the GCN-Transformer's parameters, see docs/benchmarks.md)."""
    head_hidden: int = 64
    """Hidden width of the actor, critic and cost-critic MLPs."""
    agent_ids: int = 0
    """Width R of the agent-role one-hot the heads see beside the embedding (0: none). Under
    consensus every agent's parameters are pulled onto one network, which without a role
    feature can only drive every agent alike; `agent_roles` builds the input."""
    central_critic: bool = False
    """Whether the critics also see the mean embedding of every agent of the episode (a
    centralised critic for a team reward; the actor still sees only its own agent)."""

    def validate(self) -> ModelConfig:
        """Raise ConfigError naming the first bad field; return self when all are valid."""
        require(
            self.kind in ENCODER_KINDS, "kind", f"must be one of {ENCODER_KINDS}, got {self.kind!r}"
        )
        for name in (
            "num_frames",
            "num_actions",
            "max_vehicles",
            "max_map_nodes",
            "gcn_hidden",
            "embed_dim",
            "transformer_layers",
            "transformer_heads",
            "transformer_ff",
            "n_near",
            "head_hidden",
        ):
            value = getattr(self, name)
            ok = isinstance(value, int) and not isinstance(value, bool) and value >= 1
            require(ok, name, f"must be a positive integer, got {value!r}")
        require(
            isinstance(self.gcn_layers, int) and self.gcn_layers >= 2,
            "gcn_layers",
            f"must be an integer >= 2, got {self.gcn_layers!r}",
        )
        require(
            self.embed_dim % self.transformer_heads == 0,
            "transformer_heads",
            f"must divide embed_dim={self.embed_dim}, got {self.transformer_heads}",
        )
        require(
            isinstance(self.fc_frames, int)
            and not isinstance(self.fc_frames, bool)
            and 0 <= self.fc_frames <= self.num_frames,
            "fc_frames",
            f"must be in [0, num_frames={self.num_frames}] (0: all), got {self.fc_frames!r}",
        )
        require(
            isinstance(self.neighbor_range, (int, float)) and self.neighbor_range > 0,
            "neighbor_range",
            f"must be a positive distance [m], got {self.neighbor_range!r}",
        )
        require(
            isinstance(self.fc_hidden, (tuple, list))
            and len(self.fc_hidden) >= 1
            and all(isinstance(h, int) and h >= 1 for h in self.fc_hidden),
            "fc_hidden",
            f"must be a non-empty tuple of positive integers, got {self.fc_hidden!r}",
        )
        require(
            isinstance(self.agent_ids, int)
            and not isinstance(self.agent_ids, bool)
            and self.agent_ids >= 0,
            "agent_ids",
            f"must be an integer >= 0 (0: no role feature), got {self.agent_ids!r}",
        )
        require(
            isinstance(self.central_critic, bool),
            "central_critic",
            f"must be true or false, got {self.central_critic!r}",
        )
        return self

    @property
    def fc_window(self) -> int:
        """Frames the FC baseline flattens: fc_frames, or num_frames where fc_frames is 0."""
        return self.fc_frames or self.num_frames

    @property
    def num_nodes(self) -> int:
        """Nn = max_vehicles (the ego and the others) + max_map_nodes."""
        return self.max_vehicles + self.max_map_nodes
