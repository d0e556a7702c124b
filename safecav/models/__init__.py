"""Graphs from observations, GCN-Transformer and FC encoders, actor / critic / cost heads.

cfg = ModelConfig(kind="gt")                  # or "fc"; cfg.validate() names bad fields
graphs = GraphHistory(cfg)                    # last T graphs per agent
graphs.push(obs, reset=done)                  # obs from safecav.make(...), done [B] bool
model = build_model(cfg)                      # ActorCriticCost
logits, value, cost_value = model(graphs.window())   # [B, A, K], [B, A], [B, A]
dist = masked_distribution(logits, safe_mask, epsilon)
"""

from safecav.models.agents import PerAgent
from safecav.models.config import ENCODER_KINDS, ModelConfig
from safecav.models.encoders import (
    FCEncoder,
    GCNTransformerEncoder,
    encoder_input,
    graph_config,
    make_encoder,
)
from safecav.models.graph import (
    Graph,
    build_graph,
    drop_padding,
    node_feature_names,
    num_node_features,
)
from safecav.models.heads import (
    ActorCriticCost,
    agent_heads,
    agent_outputs,
    agent_roles,
    build_model,
    masked_distribution,
    masked_log_probs,
)
from safecav.models.history import (
    FrameStack,
    GraphHistory,
    ObsHistory,
    gather_windows,
    window_index,
)

__all__ = [
    "ENCODER_KINDS",
    "ActorCriticCost",
    "FCEncoder",
    "FrameStack",
    "GCNTransformerEncoder",
    "Graph",
    "GraphHistory",
    "ModelConfig",
    "ObsHistory",
    "PerAgent",
    "agent_heads",
    "agent_outputs",
    "agent_roles",
    "build_graph",
    "build_model",
    "drop_padding",
    "encoder_input",
    "gather_windows",
    "graph_config",
    "make_encoder",
    "masked_distribution",
    "masked_log_probs",
    "node_feature_names",
    "num_node_features",
    "window_index",
]
