"""Spatial-temporal encoders over graph windows: the GCN-Transformer and the FC baseline.

Both take a Graph window (x [*, T, Nn, F], adj [*, T, Nn, Nn], mask [*, T, Nn], leading dims `*`
usually [B, A]) and return one embedding [*, embed_dim] per agent. Every op is a dense batched
matmul over all graphs and frames at once; nothing loops over agents, vehicles or frames.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from safecav.models.config import ModelConfig
from safecav.models.graph import NODE, Graph, drop_padding, num_node_features


class GCNLayer(nn.Module):
    """H' = relu(A_hat H W + b), zero on masked nodes."""

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.linear = nn.Linear(d_in, d_out)

    def forward(self, h: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # h [G, Nn, d_in], adj [G, Nn, Nn], mask [G, Nn, 1] float -> [G, Nn, d_out]
        # The bias is added after A_hat so a padded node (zero row of A_hat) stays exactly zero.
        h = torch.bmm(adj, h @ self.linear.weight.t()) + self.linear.bias
        return torch.relu(h) * mask


def transformer_block(
    layer: nn.TransformerEncoderLayer, x: torch.Tensor, last_only: bool = False
) -> torch.Tensor:
    """`layer(x)` of a pre-norm, dropout-free layer, x [G, T, D] -> [G, T, D].

    With `last_only`, `layer(x)[:, -1]` -> [G, D]: keys and values need every frame, but the
    query, the output projection and the feed-forward block only the newest one, which is all
    the encoder reads out (about 3x less work than the full layer). Written out with einsum,
    on the layer's own parameters, because torch.func.vmap (PerAgent) has no batching rule for
    the fused attention kernels; tests/models/test_models_encoders.py checks both against `layer`.
    """
    attn = layer.self_attn
    g, t, d = x.shape
    h = attn.num_heads
    dh = d // h
    y = layer.norm1(x)
    w, b = attn.in_proj_weight, attn.in_proj_bias
    k, v = F.linear(y, w[d:], b[d:]).view(g, t, 2, h, dh).unbind(2)
    if last_only:
        # One query per sequence: broadcast-multiply-sum beats thousands of 1 x T matmuls.
        x = x[:, -1:]
        q = F.linear(y[:, -1], w[:d], b[:d]).view(g, 1, h, dh)
        score = ((q * k).sum(-1) * dh**-0.5).softmax(1)  # [G, T, H]
        out = (score.unsqueeze(-1) * v).sum(1).reshape(g, 1, d)
    else:
        q = F.linear(y, w[:d], b[:d]).view(g, t, h, dh)
        score = torch.einsum("gqhd,gthd->ghqt", q, k) * dh**-0.5
        out = torch.einsum("ghqt,gthd->gqhd", score.softmax(-1), v).reshape(g, t, d)
    z = x + attn.out_proj(out)
    z = z + layer.linear2(layer.activation(layer.linear1(layer.norm2(z))))
    return z[:, 0] if last_only else z


class GCNTransformerEncoder(nn.Module):
    """GCN layers on each frame's graph, then a Transformer encoder over the T frame tokens.

    Per frame: `gcn_layers` GCN layers, readout = [ego node embedding, masked mean over the
    real nodes] -> linear -> token (embed_dim). Over frames: learned positional embeddings and
    `transformer_layers` pre-norm nn.TransformerEncoderLayer blocks (batch first, no dropout),
    then a LayerNorm; the output is the newest frame's token. The blocks run through
    `transformer_block` (the layers' own math; the last one only at the position read out).

    Not causal: every frame of the window is in the past, and only the newest token is read
    out, which sees all frames either way; letting earlier tokens (in the blocks before the last)
    see later ones can only add information.

    No parameter depends on the node count, so one model runs on any max_vehicles and
    max_map_nodes. `encode_frames` and `encode_sequence` split the work so that a trainer can
    embed each frame once and reuse the tokens over the T windows it appears in.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg.validate()
        f = num_node_features(cfg.num_actions)
        widths = [f] + [cfg.gcn_hidden] * cfg.gcn_layers
        self.gcn = nn.ModuleList(
            GCNLayer(i, o) for i, o in zip(widths[:-1], widths[1:], strict=True)
        )
        self.readout = nn.Linear(2 * cfg.gcn_hidden, cfg.embed_dim)
        self.position = nn.Parameter(torch.zeros(cfg.num_frames, cfg.embed_dim))
        nn.init.normal_(self.position, std=0.02)
        self.blocks = nn.ModuleList(
            nn.TransformerEncoderLayer(
                cfg.embed_dim,
                cfg.transformer_heads,
                cfg.transformer_ff,
                dropout=0.0,
                batch_first=True,
                norm_first=True,
            )
            for _ in range(cfg.transformer_layers)
        )
        self.norm = nn.LayerNorm(cfg.embed_dim)
        self.embed_dim = cfg.embed_dim
        self.token_dim = cfg.embed_dim  # width of what encode_frames returns

    def encode_frames(self, graph: Graph) -> torch.Tensor:
        """One token per frame: Graph with x [*, Nn, F] -> [*, embed_dim] (any leading dims)."""
        x, adj, mask = graph
        lead, n, f = x.shape[:-2], x.shape[-2], x.shape[-1]
        h = x.reshape(-1, n, f)
        a = adj.reshape(-1, n, n)
        m = mask.reshape(-1, n, 1).to(h.dtype)
        for layer in self.gcn:
            h = layer(h, a, m)
        pooled = h.sum(1) / m.sum(1).clamp(min=1.0)
        token = self.readout(torch.cat([h[:, 0], pooled], dim=-1))
        return token.reshape(*lead, self.embed_dim)

    def encode_sequence(self, tokens: torch.Tensor) -> torch.Tensor:
        """Frame tokens [*, T, embed_dim] (oldest first, T <= num_frames) -> [*, embed_dim]."""
        lead, t = tokens.shape[:-2], tokens.shape[-2]
        if t > self.cfg.num_frames:
            raise ValueError(f"window has {t} frames, more than num_frames={self.cfg.num_frames}")
        seq = tokens.reshape(-1, t, self.embed_dim) + self.position[-t:]
        for block in self.blocks[:-1]:
            seq = transformer_block(block, seq)
        out = self.norm(transformer_block(self.blocks[-1], seq, last_only=True))
        return out.reshape(*lead, self.embed_dim)

    def forward(self, graph: Graph) -> torch.Tensor:
        """Graph window x [*, T, Nn, F], adj [*, T, Nn, Nn], mask [*, T, Nn] -> [*, embed_dim]."""
        return self.encode_sequence(self.encode_frames(graph))


class FCEncoder(nn.Module):
    """The paper's FC-CA2C baseline: flattened node features through fully connected layers.

    Input per frame, for the newest `fc_window` frames (all T by default): the ego node, the
    `n_near` nearest real vehicle nodes sorted by distance (zero rows where fewer are known)
    and the `max_map_nodes` map nodes: the node features the GCN-Transformer sees, without the
    edges. Parameters depend on n_near and max_map_nodes, not on max_vehicles.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.node_features = num_node_features(cfg.num_actions)
        # Width of what encode_frames returns: one frame's flattened input.
        self.token_dim = (1 + cfg.n_near + cfg.max_map_nodes) * self.node_features
        d_in = cfg.fc_window * self.token_dim
        layers: list[nn.Module] = []
        for width in cfg.fc_hidden:
            layers += [nn.Linear(d_in, width), nn.ReLU()]
            d_in = width
        layers.append(nn.Linear(d_in, cfg.embed_dim))
        self.mlp = nn.Sequential(*layers)
        self.embed_dim = cfg.embed_dim

    def encode_frames(self, graph: Graph) -> torch.Tensor:
        """Flattened frame input, no parameters: x [*, Nn, F], mask [*, Nn] -> [*, token_dim]."""
        cfg = self.cfg
        x, _, mask = graph
        n_veh = x.shape[-2] - cfg.max_map_nodes  # ego + other vehicle slots of this graph
        if n_veh < 1 or x.shape[-1] != self.node_features:
            raise ValueError(
                f"graph x has shape {tuple(x.shape)}; FCEncoder expects [*, N_max + "
                f"max_map_nodes={cfg.max_map_nodes}, F={self.node_features}]"
            )
        veh = x[..., 1:n_veh, :]
        d2 = veh[..., NODE["rel_x"]].square() + veh[..., NODE["rel_y"]].square()
        d2 = torch.where(mask[..., 1:n_veh], d2, torch.full_like(d2, float("inf")))
        k = min(cfg.n_near, n_veh - 1)
        order = d2.topk(k, dim=-1, largest=False, sorted=True).indices
        near = veh.gather(-2, order.unsqueeze(-1).expand(*order.shape, x.shape[-1]))
        pad = x.new_zeros(*x.shape[:-2], cfg.n_near - k, x.shape[-1])
        return torch.cat([x[..., :1, :], near, pad, x[..., n_veh:, :]], dim=-2).flatten(-2)

    def encode_sequence(self, tokens: torch.Tensor) -> torch.Tensor:
        """Frame inputs [*, T, token_dim] (oldest first, T >= fc_frames) -> [*, embed_dim]."""
        if tokens.shape[-2] < self.cfg.fc_window:
            raise ValueError(
                f"window has {tokens.shape[-2]} frames, FCEncoder needs fc_frames="
                f"{self.cfg.fc_window}"
            )
        return self.mlp(tokens[..., -self.cfg.fc_window :, :].flatten(-2))

    def forward(self, graph: Graph) -> torch.Tensor:
        """Graph window x [*, T, Nn, F], mask [*, T, Nn] (adj unused) -> [*, embed_dim]."""
        t = self.cfg.fc_window
        newest = Graph(graph.x[..., -t:, :, :], graph.adj[..., -t:, :, :], graph.mask[..., -t:, :])
        return self.encode_sequence(self.encode_frames(newest))


def make_encoder(cfg: ModelConfig) -> GCNTransformerEncoder | FCEncoder:
    """The encoder `cfg.kind` names: "gt" GCNTransformerEncoder, "fc" FCEncoder."""
    cfg.validate()
    return GCNTransformerEncoder(cfg) if cfg.kind == "gt" else FCEncoder(cfg)


def encoder_input(cfg: ModelConfig, graph: Graph) -> Graph:
    """What the encoder of `cfg` is fed of `graph`: the GCN-Transformer's output does not depend
    on padding slots, so it gets the graph without them (`drop_padding`); FC gets all slots."""
    return drop_padding(graph) if cfg.kind == "gt" else graph


def graph_config(cfg: ModelConfig, obs: dict[str, torch.Tensor]) -> ModelConfig:
    """The config to build the graphs of `obs` with: the GCN-Transformer's at the scene's own
    slot counts (building padding slots costs about half of `build_graph` on `highway`,
    docs/benchmarks.md "Where a training cycle spends its time"), FC's at the model's fixed
    slots."""
    n, m = obs["vehicles"].shape[2], obs["map"].shape[2]
    if cfg.kind != "gt" or n > cfg.max_vehicles or m > cfg.max_map_nodes:
        return cfg  # (build_graph names a scene larger than the model's slots)
    return dataclasses.replace(cfg, max_vehicles=n, max_map_nodes=m)
