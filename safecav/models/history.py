"""The last T frames of observations or graphs, batched, with per-lane episode resets.

Two histories with one mechanism (a ring buffer per tensor):
  ObsHistory(T)        raw observation dicts; window() tensors [B, T, A, ...];
  GraphHistory(cfg)    built graphs; window() is Graph(x [B, A, T, Nn, F],
                       adj [B, A, T, Nn, Nn], mask [B, A, T, Nn]), the encoders' input.

GraphHistory is what a trainer should keep: each frame's graph is built once, when it arrives,
instead of T times (once per step it stays in the window). Windows are oldest first, newest
last. A lane whose episode just ended is refilled with its first new frame, so an encoder never
sees two episodes in one window and needs no per-frame validity mask.

`push` writes one frame into the ring (no copy of the window); `window()` returns a fresh,
ordered copy, and `newest()` the pushed tensors themselves, which the history never writes
into. So a trainer may keep what it got for a whole rollout without cloning.

Fast rollout recipe (the GCN runs once per frame instead of T times):
  frame = graphs.push(obs, reset)                  # Graph [B, A, ...]
  tokens.push({"tok": model.encoder.encode_frames(frame)}, reset)
  logits, v, vc = model.from_tokens(tokens.window()["tok"])  # tokens: FrameStack(T, 2)
and after every parameter update `tokens.load({"tok": model.encoder.encode_frames(
graphs.window())})`, so the cached tokens always come from the current parameters.
"""

from __future__ import annotations

import torch

from safecav.models.config import ModelConfig
from safecav.models.graph import Graph, build_graph, select_nodes


class FrameStack:
    """Last T frames of a dict of tensors [B, ...], frames stacked at `frame_dim` (>= 1).

    Also the trainer's cache of per-frame encoder tokens ({"tok": [B, A, D]}, frame_dim=2);
    `load` refills it after a parameter update.
    """

    def __init__(self, num_frames: int, frame_dim: int):
        if not isinstance(num_frames, int) or isinstance(num_frames, bool) or num_frames < 1:
            raise ValueError(f"num_frames must be a positive integer, got {num_frames!r}")
        if not isinstance(frame_dim, int) or frame_dim < 1:
            raise ValueError(f"frame_dim must be an integer >= 1 (after batch), got {frame_dim!r}")
        self.num_frames = num_frames
        self.frame_dim = frame_dim
        self._ring: dict[str, torch.Tensor] | None = None
        self._latest: dict[str, torch.Tensor] | None = None
        self._pos = 0  # ring slot of the newest frame

    def _repeat(self, value: torch.Tensor) -> torch.Tensor:
        x = value.unsqueeze(self.frame_dim)
        shape = list(x.shape)
        shape[self.frame_dim] = self.num_frames
        return x.expand(shape)

    def push(
        self, frame: dict[str, torch.Tensor], reset: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Append `frame` (tensors [B, ...]); lanes where `reset` [B] is True restart from it.

        The first push fills the whole window with `frame`. Returns `frame`.
        """
        if self._ring is None:
            self._ring = {key: self._repeat(value).clone() for key, value in frame.items()}
            self._pos = self.num_frames - 1
        else:
            if set(frame) != set(self._ring):
                raise ValueError(
                    f"frame keys {sorted(frame)} differ from the history's {sorted(self._ring)}"
                )
            d = self.frame_dim
            self._pos = (self._pos + 1) % self.num_frames
            for key, value in frame.items():  # a handful of keys, not lanes or agents
                ring = self._ring[key]
                if ring.shape[:d] + ring.shape[d + 1 :] != value.shape:
                    raise ValueError(
                        f"frame {key!r} has shape {tuple(value.shape)}, the history holds "
                        f"{tuple(ring.shape)} (batch, frames at dim {d}); call clear() first"
                    )
                ring.select(d, self._pos).copy_(value)
        self._latest = dict(frame)
        if reset is not None:
            self.reset_lanes(reset)
        return frame

    def reset_lanes(self, mask: torch.Tensor) -> None:
        """Fill every frame of the lanes where `mask` [B] is True with the latest pushed frame."""
        if self._ring is None or self._latest is None:
            raise ValueError("reset_lanes needs a pushed frame first")
        idx = mask.to(torch.bool).nonzero().squeeze(1)
        if idx.numel() == 0:
            return
        for key, ring in self._ring.items():
            ring[idx] = self._latest[key][idx].unsqueeze(self.frame_dim)

    def window(self) -> dict[str, torch.Tensor]:
        """A fresh copy of the window, T frames at `frame_dim`, oldest first."""
        if self._ring is None:
            raise ValueError("the history is empty; push a frame first")
        order = torch.arange(1, self.num_frames + 1) + self._pos
        order = (order % self.num_frames).to(next(iter(self._ring.values())).device)
        return {k: v.index_select(self.frame_dim, order) for k, v in self._ring.items()}

    def newest(self) -> dict[str, torch.Tensor]:
        """The frame pushed last (the very tensors given to `push`)."""
        if self._latest is None:
            raise ValueError("the history is empty; push a frame first")
        return dict(self._latest)

    def load(self, frames: dict[str, torch.Tensor]) -> None:
        """Replace the whole window by `frames` (tensors with T frames at `frame_dim`)."""
        for key, value in frames.items():
            if value.dim() <= self.frame_dim or value.shape[self.frame_dim] != self.num_frames:
                raise ValueError(
                    f"{key!r} has shape {tuple(value.shape)}, expected {self.num_frames} frames "
                    f"at dim {self.frame_dim}"
                )
        self._ring = {k: v.clone() for k, v in frames.items()}
        self._pos = self.num_frames - 1
        self._latest = {k: v.select(self.frame_dim, -1).clone() for k, v in frames.items()}

    def clear(self) -> None:
        """Forget all frames; the next push fills the whole window with its frame."""
        self._ring = None
        self._latest = None

    def state_dict(self) -> dict:
        """The ring, its newest frame and position, for a checkpoint."""
        return {"ring": self._ring, "latest": self._latest, "pos": torch.tensor(self._pos)}

    def load_state_dict(self, state: dict) -> None:
        self._ring, self._latest = state["ring"], state["latest"]
        self._pos = int(state["pos"])


class ObsHistory(FrameStack):
    """Last T observation dicts: push tensors [B, A, ...], window() tensors [B, T, A, ...]."""

    def __init__(self, num_frames: int):
        super().__init__(num_frames, frame_dim=1)


class GraphHistory:
    """Last T graphs per agent, built from observations as they arrive: Graph [B, A, T, ...]."""

    def __init__(self, cfg: ModelConfig):
        self.cfg = cfg.validate()
        self._stack = FrameStack(cfg.num_frames, frame_dim=2)

    def push(self, obs: dict[str, torch.Tensor], reset: torch.Tensor | None = None) -> Graph:
        """Build the graph of `obs` ([B, A, ...]) and append it; `reset` [B] restarts lanes.

        Returns the new frame, Graph(x [B, A, Nn, F], adj [B, A, Nn, Nn], mask [B, A, Nn]).
        """
        return self.push_graph(build_graph(obs, self.cfg), reset)

    def push_graph(self, graph: Graph, reset: torch.Tensor | None = None) -> Graph:
        """Append an already built one-frame graph ([B, A, ...]); returns it."""
        self._stack.push(graph._asdict(), reset)
        return graph

    def state_dict(self) -> dict:
        return self._stack.state_dict()

    def load_state_dict(self, state: dict, model_cfg: ModelConfig | None = None) -> None:
        """Restore a `state_dict`. Checkpoints from when graphs were built at the model's slot
        counts (`model_cfg`'s, more than this history's) hold padding in every frame in the
        slots beyond this config's: those are left out."""
        saved_nodes = state["ring"]["x"].shape[-2]
        if model_cfg is not None and saved_nodes == model_cfg.num_nodes != self.cfg.num_nodes:
            index = torch.tensor(
                [*range(self.cfg.max_vehicles)]
                + [model_cfg.max_vehicles + i for i in range(self.cfg.max_map_nodes)],
                device=state["ring"]["x"].device,
            )
            state = {
                **state,
                "ring": select_nodes(Graph(**state["ring"]), index)._asdict(),
                "latest": select_nodes(Graph(**state["latest"]), index)._asdict(),
            }
        self._stack.load_state_dict(state)

    def reset_lanes(self, mask: torch.Tensor) -> None:
        """Fill the whole window of lanes `mask` [B] with their latest (first new) frame."""
        self._stack.reset_lanes(mask)

    def window(self) -> Graph:
        """A fresh copy of the window, Graph(x [B, A, T, Nn, F], adj [..], mask [B, A, T, Nn])."""
        w = self._stack.window()
        return Graph(w["x"], w["adj"], w["mask"])

    def newest(self) -> Graph:
        """The frame pushed last, Graph [B, A, ...]."""
        w = self._stack.newest()
        return Graph(w["x"], w["adj"], w["mask"])

    def clear(self) -> None:
        """Forget all frames."""
        self._stack.clear()


def window_index(resets: torch.Tensor, num_frames: int) -> torch.Tensor:
    """Frame indices of every step's window in a rollout, [S, B] bool -> [S, B, T] long.

    A rollout of S steps over B lanes stores L = S + T - 1 frames per lane: frames 0 .. T-2
    are the T - 1 oldest frames of step 0's window, frame T - 1 + s is step s's newest frame.
    `resets[s, b]` is True where step s's push restarted lane b (its window is then that frame
    only). Step s's window is frames s .. s + T - 1, clamped from below at the lane's latest
    restart, exactly what the history returned at that step.
    """
    s, b = resets.shape
    t = num_frames
    steps = torch.arange(s, device=resets.device).unsqueeze(1)
    start = torch.where(resets, steps + t - 1, torch.zeros_like(steps)).cummax(0).values
    idx = steps.unsqueeze(-1) + torch.arange(t, device=resets.device)  # [S, 1, T]
    return torch.maximum(idx, start.unsqueeze(-1))


def gather_windows(frames: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Windows of per-frame values: frames [L, B, A, ...], index [S, B, T] -> [S, B, A, T, ...].

    Used with `window_index` so that a training update embeds each of the L frames once
    (encoder.encode_frames on [L, B, A, ...]) instead of S * T times.

    A gather, not advanced indexing (`frames[index, lane]`): the backward of advanced
    indexing is an accumulating index_put, which torch's CPU kernel runs with atomic float
    adds across threads, in an order that depends on how the threads are scheduled. With two
    threads on a loaded machine the gradients then differed from run to run (42 of 300
    repeats of the same backward; tests/models/test_models_history.py). The backward of gather is a
    scatter-add whose order is fixed.
    """
    s, b, t = index.shape
    lanes, agents = frames.shape[1:3]
    rest = frames.shape[3:]
    flat = index.transpose(1, 2).reshape(s * t, b, *([1] * (frames.dim() - 2)))
    picked = frames.gather(0, flat.expand(s * t, lanes, agents, *rest)).view(s, t, b, agents, *rest)
    return picked.permute(0, 2, 3, 1, *range(4, 4 + len(rest)))
