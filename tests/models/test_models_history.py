"""Frame histories: order, resets, no aliasing, rollout windows."""

import pytest
import torch

import safecav
from safecav.models import (
    FrameStack,
    GraphHistory,
    ModelConfig,
    ObsHistory,
    build_graph,
    gather_windows,
    window_index,
)


def frame(b, a, value):
    """A recognisable frame: every entry of lane i equals value + 100 i."""
    lane = torch.arange(b, dtype=torch.float32).view(b, 1, 1) * 100
    k = torch.full((b, a), value, dtype=torch.long)
    return {"v": lane + value + torch.zeros(b, a, 2), "k": k}


def test_obs_history_order_and_reset():
    b, a, t = 3, 2, 4
    h = ObsHistory(t)
    h.push(frame(b, a, 0))
    w0 = h.window()
    assert w0["v"].shape == (b, t, a, 2) and w0["k"].shape == (b, t, a)
    assert (w0["k"] == 0).all()  # the first push fills the window
    for step in range(1, 6):
        h.push(frame(b, a, step))
    w = h.window()
    assert w["k"][:, :, 0].tolist() == [[2, 3, 4, 5]] * b  # oldest first
    assert torch.equal(w0["k"], torch.zeros(b, t, a, dtype=torch.long))  # never written into
    h.push(frame(b, a, 6), reset=torch.tensor([False, True, False]))
    w = h.window()
    assert w["k"][1, :, 0].tolist() == [6, 6, 6, 6]
    assert w["k"][0, :, 0].tolist() == [3, 4, 5, 6] and w["k"][2, :, 0].tolist() == [3, 4, 5, 6]
    assert torch.equal(w["v"][1], frame(b, a, 6)["v"][1].expand(t, a, 2))
    h.push(frame(b, a, 7))
    h.reset_lanes(torch.tensor([True, False, False]))
    assert h.window()["k"][0, :, 0].tolist() == [7, 7, 7, 7]
    assert h.window()["k"][1, :, 0].tolist() == [6, 6, 6, 7]
    with pytest.raises(ValueError, match="keys"):
        h.push({"v": torch.zeros(b, a, 2)})
    with pytest.raises(ValueError, match="shape"):
        h.push({"v": torch.zeros(b + 1, a, 2), "k": torch.zeros(b + 1, a, dtype=torch.long)})
    with pytest.raises(ValueError, match="num_frames"):
        ObsHistory(0)


def test_graph_history_matches_built_graphs():
    b = 4
    env = safecav.make("intersection", num_envs=b, seed=0)
    cfg = ModelConfig(max_vehicles=6, max_map_nodes=9, num_frames=3)
    h = GraphHistory(cfg)
    obs, _ = env.reset()
    seen = [obs]
    h.push(obs)
    keep = torch.zeros(b, env.num_agents, dtype=torch.long)
    for _ in range(4):
        obs, *_ = env.step(keep)
        seen.append(obs)
        newest = h.push(obs)
    w = h.window()
    assert w.x.shape == (b, env.num_agents, 3, cfg.num_nodes, w.x.shape[-1])
    assert w.adj.shape[-3:] == (3, cfg.num_nodes, cfg.num_nodes)
    for i, o in enumerate(seen[-3:]):
        ref = build_graph(o, cfg)
        assert torch.equal(w.x[:, :, i], ref.x) and torch.equal(w.adj[:, :, i], ref.adj)
        assert torch.equal(w.mask[:, :, i], ref.mask)
    assert torch.equal(h.newest().x, newest.x)


def test_rollout_windows_reproduce_the_history():
    b, a, t, steps = 5, 2, 4, 12
    gen = torch.Generator().manual_seed(0)
    resets = torch.rand(steps, b, generator=gen) < 0.2
    resets[0, 0] = True
    h = FrameStack(t, frame_dim=2)
    h.push({"tok": torch.randn(b, a, 3, generator=gen)})
    h.push({"tok": torch.randn(b, a, 3, generator=gen)})
    frames, windows = [], []
    for s in range(steps):
        f = torch.randn(b, a, 3, generator=gen)
        h.push({"tok": f}, reset=resets[s])
        w = h.window()["tok"]  # [B, A, T, 3]
        if s == 0:
            frames += list(w[:, :, : t - 1].movedim(2, 0))
        frames.append(f)
        windows.append(w)
    idx = window_index(resets, t)
    assert idx.shape == (steps, b, t)
    got = gather_windows(torch.stack(frames), idx)
    assert got.shape == (steps, b, a, t, 3)
    assert torch.equal(got, torch.stack(windows))


def test_gather_windows_gradient_does_not_depend_on_the_threads():
    # The rollout's window gather at training size (L = 20 frames, B = 64, A = 3, 64-wide
    # tokens): its gradient must be the one the serial order gives, on every call with two
    # threads. Advanced indexing's accumulating backward adds across threads in the order
    # they are scheduled: it differed from the one-thread gradient on every call, and from
    # call to call in 42 of 300 repeats on a loaded machine.
    threads = torch.get_num_threads()
    gen = torch.Generator().manual_seed(0)
    frames = torch.randn(20, 64, 3, 64, generator=gen, requires_grad=True)
    index = window_index(torch.rand(16, 64, generator=gen) < 0.05, 5)
    upstream = torch.randn(16, 64, 3, 5, 64, generator=gen)

    def gradient() -> torch.Tensor:
        frames.grad = None
        (gather_windows(frames, index) * upstream).sum().backward()
        return frames.grad.clone()

    try:
        torch.set_num_threads(1)
        serial = gradient()
        torch.set_num_threads(2)
        threaded = [gradient() for _ in range(20)]
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(serial, g) for g in threaded)
    lane = torch.arange(64).view(1, -1, 1).expand_as(index)
    expect = torch.zeros(20, 64, 3, 64, dtype=torch.float64)
    expect.index_put_((index, lane), upstream.double().transpose(2, 3), accumulate=True)
    assert torch.allclose(serial.double(), expect, atol=1e-5)


def test_frame_stack_load():
    h = FrameStack(3, frame_dim=2)
    tokens = torch.randn(2, 4, 3, 8)
    h.load({"tok": tokens})
    assert torch.equal(h.window()["tok"], tokens)
    new = torch.randn(2, 4, 8)
    h.push({"tok": new})
    assert torch.equal(h.window()["tok"], torch.cat([tokens[:, :, 1:], new.unsqueeze(2)], 2))
    with pytest.raises(ValueError, match="frames"):
        h.load({"tok": torch.randn(2, 4, 2, 8)})
