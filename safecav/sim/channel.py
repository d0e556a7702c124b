"""A V2X channel: latency, packet loss, noisy shared values and faulty senders.

Every decision step each sender broadcasts one packet: a CAV k its own state (position,
speed, heading, acceleration, target lane, last action) and its own detections; the roadside
radar the vehicles in its disc. A packet sent at step t' reaches CAV a at step t' + L (L, the
latency in steps, per episode) if a was within `comm_range` of the sender at t' and the packet
was not lost. What an agent knows of a vehicle is then its own sensing (exact, age 0) or the
freshest packet about it that arrived (age = now - send time), forgotten after `max_age`.

Loss models (per directed link and receive step):

- `iid`: each packet lost with probability `loss`;
- `distance`: delivered with probability (1 - loss) * PDR(r) at link distance r, PDR the
  logistic packet-delivery-ratio curve PDR(r) = 1 / (1 + exp((r - r50) / w)). The shape is the
  one DSRC field measurements report, a delivery ratio near one at short range falling smoothly
  to near zero around the radio's range (F. Bai, D. D. Stancil and H. Krishnan, "Toward
  understanding characteristics of dedicated short range communications (DSRC) from a
  perspective of vehicular network engineers", ACM MobiCom 2010); r50 and w are scaled to this
  simulator's 100 m radio range;
- `bursty`: a Gilbert-Elliott chain per link, every packet lost in the bad state and none in
  the good one, with mean bad-spell length `burst_length` and stationary loss rate `loss`.

Shared positions (s and d on the road) and speeds carry zero-mean Gaussian noise truncated at
`NOISE_TRUNCATION` standard deviations, so the receiver has a hard bound for it (`bounds`).
Faults: a CAV that shares its own position shifted along its road, a CAV that stops sending,
a radar that goes silent. A packet that contradicts the receiver's own sensing beyond what the
noise and the vehicle's motion since the send time allow flags its sender, whose packets that
receiver ignores for the rest of the episode (own sensing wins).

Everything is batched over episodes, receivers, senders and vehicles; random numbers come from
the episode's hash keys, so the same seed gives the same losses and noise for any B.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safecav.sim.rng import combine, hash_streams, mix_key, to_unit
from safecav.sim.road import RoadMap
from safecav.sim.sensing import SOURCE_INFRA, SOURCE_NONE, SOURCE_OWN, SOURCE_RELAY, SOURCE_V2V
from safecav.sim.state import ROLE_CAV, BatchOps, WorldState
from safecav.sim.vehicle import VehicleParams

LOSS_MODELS = ("iid", "distance", "bursty")
FAULTS = ("none", "shifted-position", "silent-sender", "silent-radar")
NOISE_TRUNCATION = 3.0
"""Shared-value noise is cut at this many standard deviations, so its bound is hard [-]."""
NEVER = -(1 << 40)
"""Send step of what was never received (its age is effectively infinite)."""
UNKNOWN_AGE = 1.0e4
"""Age reported for what was never received (finite, so observations stay finite) [s]."""
CHECK_TOLERANCE = 0.05
"""Slack of the consistency check for float rounding [m]."""

# Fields of a shared vehicle state, as columns of one float tensor (small integers are exact;
# x, y and road .. last_action stay adjacent: observations read them as slices).
FIELDS = ("x", "y", "s", "d", "heading", "speed", "accel", "road", "lane", "target_lane",
          "last_action", "length", "width")  # fmt: skip
F = {name: i for i, name in enumerate(FIELDS)}

_S_LOSS, _S_BURST, _S_NOISE, _S_EPISODE = 71, 72, 73, 74
"""Hash streams of the channel (distinct from the scenarios')."""


@dataclass(frozen=True)
class ChannelParams:
    """The channel's settings (from `WorldConfig`'s `v2x_*` keys)."""

    dt: float
    """Decision step [s]."""
    comm_range: float
    """Radio range [m]."""
    latency: float = 0.0
    """Delay from send to receipt [s], a whole number of steps (rounded)."""
    loss: float = 0.0
    """Packet loss probability (iid), its scale (distance) or stationary rate (bursty) [-]."""
    loss_model: str = "iid"
    """One of LOSS_MODELS."""
    burst_length: float = 0.5
    """Mean length of a bad spell of the bursty model [s]."""
    pdr_midpoint: float = 70.0
    """Distance at which the distance model delivers half the packets [m]."""
    pdr_width: float = 10.0
    """Width of the distance model's fall-off [m]."""
    position_noise: float = 0.0
    """Standard deviation of shared positions, along and across the road [m]."""
    speed_noise: float = 0.0
    """Standard deviation of shared speeds [m/s]."""
    max_age: float = 1.0
    """Knowledge older than this is forgotten [s]."""
    randomize: bool = False
    """Draw each episode's latency in [0, latency] and loss in [0, loss] (training)."""
    fault: str = "none"
    """One of FAULTS."""
    fault_sender: int = 0
    """The CAV (agent index) that is faulty for `shifted-position` and `silent-sender`."""
    fault_shift: float = 10.0
    """Shift of the faulty CAV's shared position along its road [m]."""
    fault_onset: float = 0.0
    """Time from which the fault acts [s]."""
    lateral_speed: float = 3.5
    """Bound on any vehicle's lateral speed, for the reach of stale knowledge [m/s]: the path
    tracker steers at most towards its look-ahead point, at least `lookahead_time` ahead, one
    lane away, so v |sin psi| <= lane_width / lookahead_time (the env sets it from its road;
    `tests/sim/test_channel.py` measures the simulator's peak)."""
    progress_ratio: float = 1.0
    """Least share of its travel a vehicle progresses along its road [-]: turned by psi it
    progresses travel * cos(psi), and the path tracker turns it at most towards its look-ahead
    point, one lane away and at least `lookahead_min` ahead (the env sets it to
    lookahead_min / hypot(lookahead_min, lane_width); a pull-out at a crawl turns a car by up to
    that bearing)."""

    @property
    def latency_steps(self) -> int:
        return int(round(self.latency / self.dt))

    @property
    def position_bound(self) -> float:
        """Largest error of a shared s or d [m]."""
        return NOISE_TRUNCATION * self.position_noise

    @property
    def speed_bound(self) -> float:
        """Largest error of a shared speed [m/s]."""
        return NOISE_TRUNCATION * self.speed_noise


@dataclass
class ChannelState(BatchOps):
    """The channel's memory, batch first: packets in flight and what each agent received."""

    sent: torch.Tensor  # [B, R, N, F] shared fields of every vehicle at each ring slot
    contains: torch.Tensor  # [B, R, S, N] bool, what sender k's packet of that slot reports
    sent_alive: torch.Tensor  # [B, R, N] bool
    sent_step: torch.Tensor  # [B, R] long, step the slot was written at (-1: empty)
    memory: torch.Tensor  # [B, A, N, F] freshest received values (noisy, at send time)
    memory_step: torch.Tensor  # [B, A, N] long, send step of `memory` (NEVER: nothing)
    memory_source: torch.Tensor  # [B, A, N] long, SOURCE_* of `memory`
    memory_sender: torch.Tensor  # [B, A, N] long, sender index of `memory` (-1: none)
    radar_step: torch.Tensor  # [B, A] long, send step of the newest radar packet received
    flagged: torch.Tensor  # [B, A, S] bool, senders found faulty by each agent
    heard_step: torch.Tensor  # [B, A, A] long, send step of the newest packet received from
    # each CAV (NEVER: none)
    bad: torch.Tensor  # [B, A, S] bool, Gilbert-Elliott state of each link
    latency_steps: torch.Tensor  # [B] long, this episode's latency
    loss: torch.Tensor  # [B] this episode's loss parameter


@dataclass
class Received:
    """What each agent knows now through its sensors and the channel, [B, A, N] unless noted."""

    values: torch.Tensor  # [B, A, N, F] believed shared fields (zero where unknown)
    known: torch.Tensor  # bool
    source: torch.Tensor  # long, SOURCE_*
    own: torch.Tensor  # bool, own sensing now
    age: torch.Tensor  # time since the values were measured [s] (0 for own sensing)
    shared: torch.Tensor  # bool, the vehicle's own packet of this step arrived (its
    # acceleration, target lane and last action are known)
    shared_age: torch.Tensor  # age of that packet [s] (0 where not `shared`)
    heard: torch.Tensor  # bool, a CAV whose own packets reach the agent (one arrived within
    # `max_age`): it is known to be connected and to run the shield. A flagged sender counts:
    # the flag marks what it shares as wrong, and the shield never uses its packets' content
    # for what it is heard for (`safety.relevant.follower_keeps`)
    radar_age: torch.Tensor  # [B, A] age of the newest radar packet [s] (UNKNOWN_AGE: none)


def num_senders(num_agents: int) -> int:
    """S: the CAVs, then the radar (a row that stays empty where there is none)."""
    return num_agents + 1


def empty_state(
    params: ChannelParams,
    batch: int,
    num_agents: int,
    num_vehicles: int,
    lane_hash: torch.Tensor,  # [E]
    episode: torch.Tensor,  # [E] long
    device: torch.device,
) -> ChannelState:
    """The channel at the start of an episode: nothing sent or received; per-episode latency,
    loss and link states drawn from the episode's keys."""
    b, a, n, s = batch, num_agents, num_vehicles, num_senders(num_agents)
    ring = params.latency_steps + 1
    prefix = combine(lane_hash, mix_key(episode))
    u = to_unit(hash_streams(prefix, (_S_EPISODE,), torch.arange(2 + a * s, device=device)))
    u = u[:, 0]  # [E, 2 + A S]
    latency = torch.full((b,), params.latency_steps, dtype=torch.long, device=device)
    loss = torch.full((b,), params.loss, device=device)
    if params.randomize:
        latency = torch.floor(u[:, 0] * (params.latency_steps + 1)).long()
        latency = latency.clamp(max=params.latency_steps)
        loss = u[:, 1] * params.loss
    bad = u[:, 2:].view(b, a, s) < loss.view(b, 1, 1)  # the chain's stationary distribution
    return ChannelState(
        sent=torch.zeros(b, ring, n, len(FIELDS), device=device),
        contains=torch.zeros(b, ring, s, n, dtype=torch.bool, device=device),
        sent_alive=torch.zeros(b, ring, n, dtype=torch.bool, device=device),
        sent_step=torch.full((b, ring), -1, dtype=torch.long, device=device),
        memory=torch.zeros(b, a, n, len(FIELDS), device=device),
        memory_step=torch.full((b, a, n), NEVER, dtype=torch.long, device=device),
        memory_source=torch.zeros(b, a, n, dtype=torch.long, device=device),
        memory_sender=torch.full((b, a, n), -1, dtype=torch.long, device=device),
        radar_step=torch.full((b, a), NEVER, dtype=torch.long, device=device),
        flagged=torch.zeros(b, a, s, dtype=torch.bool, device=device),
        heard_step=torch.full((b, a, a), NEVER, dtype=torch.long, device=device),
        bad=bad,
        latency_steps=latency,
        loss=loss,
    )


def shared_fields(state: WorldState) -> torch.Tensor:
    """The true values of every vehicle's shared fields, [B, N, F]."""
    cols = {
        "x": state.pos[..., 0],
        "y": state.pos[..., 1],
        "s": state.s,
        "d": state.d,
        "heading": state.heading,
        "speed": state.speed,
        "accel": state.accel,
        "road": state.road,
        "lane": state.lane,
        "target_lane": state.target_lane,
        "last_action": state.last_action,
        "length": state.length,
        "width": state.width,
    }
    return torch.stack([cols[name].to(torch.float32) for name in FIELDS], -1)


def reach(
    s: torch.Tensor,
    v: torch.Tensor,
    age: torch.Tensor,
    params: ChannelParams,
    p: VehicleParams,
    noisy: torch.Tensor | float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where a vehicle shared at progress `s` [m] and speed `v` [m/s], `age` [s] ago, can be now:
    s_lo, s_hi [m] and v_lo, v_hi [m/s], with the noise bounds where `noisy` (1: a received
    value, 0: own sensing). Braking at most `max_decel` plus air drag at top speed (stopping
    at zero, no reverse), accelerating at most `max_accel`, progressing along its road at
    least `progress_ratio` of its travel. With zero age and noise it returns s and v
    unchanged."""
    pb, sb = params.position_bound * noisy, params.speed_bound * noisy
    decel = p.max_decel + p.air_drag * p.engine_top_speed**2
    v0 = (v - sb).clamp(min=0.0)
    t_stop = (v0 / decel).clamp(max=age)
    travel_lo = (v0 * t_stop - 0.5 * decel * t_stop * t_stop) * params.progress_ratio
    v1 = v + sb
    travel_hi = v1 * age + 0.5 * p.max_accel * age * age
    s_lo = s - pb + travel_lo
    s_hi = s + pb + travel_hi
    v_lo = (v0 - decel * age).clamp(min=0.0)
    v_hi = (v1 + p.max_accel * age).clamp(max=p.engine_top_speed)
    return s_lo, s_hi, v_lo, v_hi


def lateral_reach(
    age: torch.Tensor, params: ChannelParams, noisy: torch.Tensor | float = 1.0
) -> torch.Tensor:
    """How far a shared lateral offset d can be from the vehicle's d now [m]."""
    return params.position_bound * noisy + params.lateral_speed * age


def _truncated_normal(u: torch.Tensor) -> torch.Tensor:
    """Standard normal quantiles of uniforms `u`, cut at +-NOISE_TRUNCATION."""
    z = math.sqrt(2.0) * torch.erfinv((2.0 * u - 1.0).clamp(-1 + 1e-7, 1 - 1e-7))
    return z.clamp(-NOISE_TRUNCATION, NOISE_TRUNCATION)


def receive(
    params: ChannelParams,
    state: WorldState,  # the world now
    own: torch.Tensor,  # [B, A, N] bool, each agent's own detections now
    radar_seen: torch.Tensor,  # [B, N] bool, what the radar sees now
    road: RoadMap,
    vehicle: VehicleParams,
    chan: ChannelState,  # the channel before this step's receipt
    lane_hash: torch.Tensor,  # [B] the lanes' key hashes
) -> tuple[Received, ChannelState]:
    """Send this step's packets, deliver those due, update what every agent knows."""
    b, n = state.batch_size, state.num_vehicles
    a = own.shape[1]
    s_count = num_senders(a)
    dev = state.pos.device
    ring = chan.sent.shape[1]
    bidx = torch.arange(b, device=dev)
    # 1. This step's packets into the ring.
    slot = state.step % ring
    truth = shared_fields(state)
    contains_now = torch.zeros(b, s_count, n, dtype=torch.bool, device=dev)
    contains_now[:, :a] = own | torch.eye(a, n, dtype=torch.bool, device=dev)
    contains_now[:, :a] &= state.alive[:, :a].unsqueeze(-1)
    contains_now[:, a] = radar_seen
    sent, contains = chan.sent.clone(), chan.contains.clone()
    sent_alive, sent_step = chan.sent_alive.clone(), chan.sent_step.clone()
    sent[bidx, slot] = truth
    contains[bidx, slot] = contains_now
    sent_alive[bidx, slot] = state.alive
    sent_step[bidx, slot] = state.step
    # 2. The packets due now were sent at t' = t - L.
    send_step = state.step - chan.latency_steps
    read = send_step % ring
    valid = (sent_step[bidx, read] == send_step) & (send_step >= 0)  # [B]
    pkt = sent[bidx, read]  # [B, N, F]
    pkt_contains = contains[bidx, read] & valid.view(b, 1, 1)  # [B, S, N]
    pkt_alive = sent_alive[bidx, read]  # [B, N]
    age_pkt = chan.latency_steps.to(torch.float32) * params.dt  # [B]
    # 3. Links at send time: receiver a and sender k in range and in the scene.
    rx = pkt[:, :a, [F["x"], F["y"]]]  # [B, A, 2]
    senders = torch.zeros(b, s_count, 2, device=dev)
    senders[:, :a] = rx
    sender_on = torch.zeros(b, s_count, dtype=torch.bool, device=dev)
    sender_on[:, :a] = pkt_alive[:, :a]
    if road.radar_position is not None:
        senders[:, a] = torch.tensor(road.radar_position, device=dev)
        sender_on[:, a] = True
    dist = torch.linalg.vector_norm(rx.unsqueeze(2) - senders.unsqueeze(1), dim=-1)  # [B,A,S]
    link = (dist <= params.comm_range) & sender_on.unsqueeze(1) & pkt_alive[:, :a].unsqueeze(2)
    link = link & ~torch.eye(a, s_count, dtype=torch.bool, device=dev)
    # 4. Loss, per link and receive step; the Gilbert-Elliott chain moves on first.
    # Only the draws a cell needs (the simulator is dispatch-bound; a draw's value does not
    # depend on how many others are made).
    keys = combine(combine(lane_hash, mix_key(state.episode)), mix_key(state.step))
    links = torch.arange(a * s_count, device=dev)
    if params.loss_model == "bursty":
        u = to_unit(hash_streams(keys, (_S_LOSS, _S_BURST), links))
        u_loss, u_burst = u[:, 0].view(b, a, s_count), u[:, 1].view(b, a, s_count)
    else:
        u_loss = to_unit(hash_streams(keys, (_S_LOSS,), links))[:, 0].view(b, a, s_count)
    loss = chan.loss.view(b, 1, 1)
    bad = chan.bad
    if params.loss_model == "iid":
        lost = u_loss < loss
    elif params.loss_model == "distance":
        pdr = torch.sigmoid((params.pdr_midpoint - dist) / params.pdr_width)
        lost = u_loss >= (1.0 - loss) * pdr
    else:
        leave_bad = min(1.0, params.dt / max(params.burst_length, 1e-9))
        enter_bad = torch.where(loss < 1.0, leave_bad * loss / (1.0 - loss).clamp(min=1e-9), 1.0)
        bad = torch.where(bad, u_burst >= leave_bad, u_burst < enter_bad.clamp(max=1.0))
        bad = bad | (loss >= 1.0)
        lost = bad
    delivered = link & ~lost
    on_fault = state.time >= params.fault_onset  # [B] (receive time, for silences)
    if params.fault == "silent-sender":
        delivered[:, :, params.fault_sender] &= ~on_fault.view(b, 1)
    elif params.fault == "silent-radar":
        delivered[:, :, a] &= ~on_fault.view(b, 1)
    # 5. Packet values: noisy s, d and speed per (sender, vehicle); a shifted faulty sender.
    vals = pkt.unsqueeze(1).expand(b, s_count, n, len(FIELDS))  # [B, S, N, F]
    noisy = params.position_noise > 0 or params.speed_noise > 0
    altered = noisy or params.fault == "shifted-position"
    if altered:
        vals = vals.clone()
    if noisy:
        cells = torch.arange(3 * s_count * n, device=dev)
        z = _truncated_normal(to_unit(hash_streams(keys, (_S_NOISE,), cells))[:, 0])
        z = z.view(b, s_count, n, 3)
        vals[..., F["s"]] += params.position_noise * z[..., 0]
        vals[..., F["d"]] += params.position_noise * z[..., 1]
        vals[..., F["speed"]] = (vals[..., F["speed"]] + params.speed_noise * z[..., 2]).clamp(
            min=0.0
        )
    if params.fault == "shifted-position":
        k = params.fault_sender
        acting = send_step.to(torch.float32) * params.dt >= params.fault_onset - 1e-6
        shift = params.fault_shift * acting.to(torch.float32)
        vals[:, k, k, F["s"]] += shift
    if altered:
        road_v = vals[..., F["road"]].to(torch.long).clamp(0, road.num_roads - 1)
        xy = road.cartesian(vals[..., F["s"]], vals[..., F["d"]], road_v)
        vals[..., F["x"]], vals[..., F["y"]] = xy[..., 0], xy[..., 1]
    # 6. Consistency with own sensing: a packet that reports a vehicle the receiver sees
    # where it cannot be flags its sender.
    age_b = age_pkt.view(b, 1, 1)
    s_lo, s_hi, _, _ = reach(vals[..., F["s"]], vals[..., F["speed"]], age_b, params, vehicle)
    now = truth.unsqueeze(1)  # [B, 1, N, F]
    tol = CHECK_TOLERANCE
    off = (
        (now[..., F["s"]] < s_lo - tol)
        | (now[..., F["s"]] > s_hi + tol)
        | ((now[..., F["d"]] - vals[..., F["d"]]).abs() > lateral_reach(age_b, params) + tol)
        | (now[..., F["road"]] != vals[..., F["road"]])
    )  # [B, S, N]
    wrong = (pkt_contains & off).unsqueeze(1) & own.unsqueeze(2)  # [B, A, S, N]
    flagged = chan.flagged | (delivered & wrong.any(-1))
    arrived = delivered  # a flagged CAV's packets still show it is connected (`heard`)
    delivered = delivered & ~flagged
    # 7. The best packet about each vehicle: its own, else a CAV's relay, else the radar's.
    rank = torch.ones(s_count, n, dtype=torch.uint8, device=dev)  # radar row: infra
    rank[:a] = 2
    rank[:a, :a] = torch.where(torch.eye(a, dtype=torch.bool, device=dev), 3, 2)
    score = (delivered.unsqueeze(-1) & pkt_contains.unsqueeze(1)).to(torch.uint8) * rank
    best, chosen = score.max(2)  # [B, A, N]
    best = best.long()
    got = best > 0
    code = torch.tensor([SOURCE_NONE, SOURCE_INFRA, SOURCE_RELAY, SOURCE_V2V], device=dev)
    picked = vals.gather(1, chosen.unsqueeze(-1).expand(b, a, n, len(FIELDS)))
    # 8. Memory: new arrivals replace older knowledge; a flagged sender's is dropped.
    dropped = flagged.gather(2, chan.memory_sender.clamp(min=0)) & (chan.memory_sender >= 0)
    memory = torch.where(got.unsqueeze(-1), picked, chan.memory)
    memory_step = torch.where(got, send_step.view(b, 1, 1), chan.memory_step)
    memory_step = torch.where(dropped & ~got, NEVER, memory_step)
    memory_source = torch.where(got, code[best], chan.memory_source)
    memory_sender = torch.where(got, chosen, chan.memory_sender)
    radar_got = delivered[:, :, a] & valid.view(b, 1)
    radar_step = torch.where(radar_got, send_step.view(b, 1), chan.radar_step)
    cav_got = arrived[:, :, :a] & valid.view(b, 1, 1)
    heard_step = torch.where(cav_got, send_step.view(b, 1, 1), chan.heard_step)
    new_chan = ChannelState(
        sent=sent,
        contains=contains,
        sent_alive=sent_alive,
        sent_step=sent_step,
        memory=memory,
        memory_step=memory_step,
        memory_source=memory_source,
        memory_sender=memory_sender,
        radar_step=radar_step,
        flagged=flagged,
        heard_step=heard_step,
        bad=bad,
        latency_steps=chan.latency_steps,
        loss=chan.loss,
    )
    # 9. What each agent knows now: own sensing, else remembered packets young enough.
    age = (state.step.view(b, 1, 1) - memory_step).to(torch.float32) * params.dt
    alive_now = state.alive.unsqueeze(1)
    remembered = (age <= params.max_age + 1e-6) & alive_now
    self_mask = torch.eye(a, n, dtype=torch.bool, device=dev)
    known = (own | remembered) & ~self_mask & alive_now
    # Own sensing measures the kinematics now; what only the vehicle itself can tell (its
    # acceleration, target lane, last action) comes from its packet.
    values = torch.where(own.unsqueeze(-1), truth.unsqueeze(1), memory)
    for name in ("accel", "target_lane", "last_action"):
        values[..., F[name]] = memory[..., F[name]]
    values = values * known.unsqueeze(-1)
    source = torch.where(own, SOURCE_OWN, torch.where(remembered, memory_source, SOURCE_NONE))
    source = torch.where(known, source, SOURCE_NONE)
    age = torch.where(own, 0.0, age) * known
    cav = (state.role == ROLE_CAV).unsqueeze(1)
    shared = got & (best == 3) & known & cav & valid.view(b, 1, 1)
    radar_age = (state.step.view(b, 1) - radar_step).to(torch.float32) * params.dt
    radar_age = radar_age.clamp(max=UNKNOWN_AGE)
    heard_age = (state.step.view(b, 1, 1) - heard_step).to(torch.float32) * params.dt
    heard = torch.zeros_like(known)
    heard[:, :, :a] = (heard_age <= params.max_age + 1e-6) & alive_now[..., :a]
    received = Received(
        values=values,
        known=known,
        source=source,
        own=own,
        age=age,
        shared=shared,
        shared_age=age_pkt.view(b, 1, 1) * shared,
        heard=heard,
        radar_age=radar_age,
    )
    return received, new_chan
