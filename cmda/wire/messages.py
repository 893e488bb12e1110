"""Wire messages: one frozen dataclass per message (docs/protocol.md).

Every message starts with a :class:`Header` (protocol version, run id, sender, sequence
number, step, send time). Arrays are float64. Encoding lives in :mod:`cmda.wire.codec`, key
expressions in :mod:`cmda.wire.keys`, checks of decoded messages in :mod:`cmda.wire.validate`.

Each message has an explicit ``TYPE_ID``, its tag on the wire; the field order of each class is
its byte layout. Both are part of the protocol: changing either needs a new
``PROTOCOL_VERSION`` (``tests/unit/cmda/wire/test_codec.py`` pins the bytes of every type).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

PROTOCOL_VERSION = 2  # 2: Command.incarnation (the coordinator's incarnation id, issue #12); FallbackLaw and
#                       AgentStatus were added within 2 (new types; a receiver drops a type it does not know)


@dataclass(frozen=True)
class Header:
    version: int
    run_id: str
    sender: str
    seq: int
    step: int
    send_time: float  # seconds since the epoch, sender's clock


@dataclass(frozen=True)
class Observation:
    """Agent -> coordinator at step ``t``: ``x_t``, ``u^a_t`` and what it applied at ``t-1``."""

    TYPE_ID: ClassVar[int] = 1
    header: Header
    x: np.ndarray            # (d,)
    u_a: np.ndarray          # (m,)  adaptive component K_t phi(x_t)
    applied_plan_id: int     # plan whose element was applied at t-1 (-1: fallback / none)
    applied_index: int       # index of that element in the plan (-1: fallback / none)
    applied_u_m: np.ndarray  # (m,)  MPC component applied at t-1 (in-band acknowledgement)
    applied_source: int      # 0 fresh, 1 buffered plan, 2 fallback (at t-1; -1 at t=0)
    final: bool              # the agent has finished its run (x is x_T)


@dataclass(frozen=True)
class Command:
    """Coordinator -> agent: the whole planned sequence from ``start_step``.

    ``incarnation`` is the sending coordinator's incarnation id (16 hex digits, also the last chunk
    of its liveliness token ``cmda/<run>/alive/coordinator/<incarnation>``); ``plan_id`` is ordered
    per incarnation (an agent follows one incarnation at a time: ``agent/gate.py``).
    """

    TYPE_ID: ClassVar[int] = 2
    header: Header
    incarnation: str
    plan_id: int
    start_step: int
    u_plan: np.ndarray   # (N, m)   u^m_{s|s} .. u^m_{s+N-1|s}
    x_plan: np.ndarray   # (N+1, d) planned nominal states
    x_ref: np.ndarray    # (d,) x^r_s   (for the agent's telemetry)
    u_ref: np.ndarray    # (m,) u^r_s
    ok: bool             # False: the solver failed, this is the shifted previous plan
    solve_ms: float
    predicted: bool      # True: solved on a predicted state (observation missing)


@dataclass(frozen=True)
class AgentTelemetry:
    TYPE_ID: ClassVar[int] = 3
    header: Header
    t: float
    x: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    u_m: np.ndarray
    u_a: np.ndarray
    u: np.ndarray
    K: np.ndarray          # (m, q) K_{t+1} after the update
    weight_error: float    # ||K + W||_F (ground truth, simulation only)
    lyapunov: float        # V_a(K)
    source: int
    saturated: bool
    deadline_misses: int
    round_trip_ms: float   # state sent -> command received at this step (nan if none)


@dataclass(frozen=True)
class AgentInfo:
    """Static description an agent publishes when it joins (for the dashboard)."""

    TYPE_ID: ClassVar[int] = 4
    header: Header
    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    neg_W: np.ndarray      # -W: the ground truth the simulated plant knows
    dt: float
    steps: int


@dataclass(frozen=True)
class DesignInfo:
    """What the coordinator designed for an agent (tightened sets, reference)."""

    TYPE_ID: ClassVar[int] = 5
    header: Header
    agent: str
    x_r_lo: np.ndarray
    x_r_hi: np.ndarray
    u_r_lo: np.ndarray
    u_r_hi: np.ndarray
    x_ref: np.ndarray      # (Ng+1, d) governor reference
    u_ref: np.ndarray      # (Ng, m)


@dataclass(frozen=True)
class CoordinatorTelemetry:
    TYPE_ID: ClassVar[int] = 6
    header: Header
    agent: str
    solve_ms: float
    step_ms: float
    ok: bool
    predicted: bool
    failures: int
    active_agents: int


@dataclass(frozen=True)
class CoordinatorTick:
    """Coordinator -> observers (``tel/coordinator/coordinator``), once per tick (issue #22): the solve of every
    agent served in one turn of its loop, one column per field (``agents`` is their ids joined by ``,``;
    ``ok`` and ``predicted`` are 0/1), and the tick's own figures. :meth:`rows` gives the
    :class:`CoordinatorTelemetry` of each agent (what the coordinator sent per agent before). A tick with
    more agents than one ``str`` field holds is sent as several."""

    TYPE_ID: ClassVar[int] = 13
    header: Header
    agents: str
    steps: np.ndarray        # (k,)
    solve_ms: np.ndarray     # (k,)
    step_ms: np.ndarray      # (k,)
    ok: np.ndarray           # (k,) 0/1
    predicted: np.ndarray    # (k,) 0/1
    failures: np.ndarray     # (k,) MPC failures of each agent so far
    active_agents: int
    tick_ms: float           # the whole tick: scheduling, solves, commands
    late: int                # observations dropped in this tick: past their deadline
    deferred: int            # agents not served in this tick: overload
    overloaded_ticks: int    # ticks so far with deferred agents

    def rows(self) -> tuple[CoordinatorTelemetry, ...]:
        h = self.header
        ids = self.agents.split(",") if self.agents else []
        return tuple(CoordinatorTelemetry(Header(h.version, h.run_id, h.sender, h.seq, int(st), h.send_time), a,
                                          float(sm), float(pm), bool(ok), bool(pr), int(f), self.active_agents)
                     for a, st, sm, pm, ok, pr, f in zip(ids, self.steps, self.solve_ms, self.step_ms, self.ok,
                                                         self.predicted, self.failures))


@dataclass(frozen=True)
class LinkTelemetry:
    TYPE_ID: ClassVar[int] = 7
    header: Header
    link: str               # e.g. "a1/up"
    sent: int
    delivered: int
    dropped: int
    duplicated: int
    in_flight: int
    loss_rate: float
    delay_ms: float         # delay of the last delivered message (nan if none)


@dataclass(frozen=True)
class Event:
    TYPE_ID: ClassVar[int] = 8
    header: Header
    level: str              # info | warn | error
    text: str


@dataclass(frozen=True)
class Envelope:
    """An emulated-link wrapper used with ``--clock lockstep`` when the scenario has ``links:``.

    The sending node decides the fate of the inner message with its seeded ``netem.Link`` and
    always sends the envelope, so that the receiver can advance its virtual clock
    deterministically: ``deliver_at`` holds the virtual arrival time of every surviving copy
    (empty: the message was lost; two entries: duplicated). The receiver releases the payload
    only when its virtual clock reaches ``deliver_at``; a lost message gives it nothing but the
    fact that the sender's step has passed. ``header.step`` is the inner message's step.
    """

    TYPE_ID: ClassVar[int] = 9
    header: Header
    link: str
    deliver_at: np.ndarray   # (k,) virtual arrival times [s] of the surviving copies
    payload: bytes           # the encoded inner message (empty when k == 0)


@dataclass(frozen=True)
class FallbackLaw:
    """Coordinator -> agent (on ``cmd/<id>``, before its first command and whenever an agent reports it has
    none): the local feedback the agent runs on its own state once its plan runs out (issue #20,
    ``coordinator/fallback.py``): tube MPC's ancillary law around the agent's governor reference,
    ``u^m = u^r_t + K (x - x^r_t)`` (``x^r_t = x_ref[t - ref_offset]``, the equilibrium once the reference
    has ended: ``u_e + K (x - x_e)``), ``u = sat_U(u^m + u^a)``.

    ``P`` and the levels describe where the design promises anything, once the reference is at
    ``x_e``: inside ``{(x - x_e)' P (x - x_e) <= level_robust}`` the true closed loop stays there for as
    long as the coordinator is silent; ``level_nominal`` (>= ``level_robust``) only once adaptation has
    cancelled the disturbance (0: nowhere). Never emulated (control plane, like the join).
    """

    TYPE_ID: ClassVar[int] = 10
    header: Header
    incarnation: str
    x_e: np.ndarray          # (d,)
    u_e: np.ndarray          # (m,)
    K: np.ndarray            # (m, d)
    P: np.ndarray            # (d, d)
    level_nominal: float
    level_robust: float
    ref_offset: int          # the agent's step at which x_ref[0] holds
    x_ref: np.ndarray        # (Ng + 1, d) the governor reference
    u_ref: np.ndarray        # (Ng, m)


@dataclass(frozen=True)
class AgentStatus:
    """Agent -> coordinator (``obs/<id>``) and observers (``tel/status/<id>``): where the agent stands.

    Sent when the agent starts, when a coordinator token appears or disappears, when what it applies
    changes source, and every second. ``join_step``/``join_x`` are the step and state its reference
    was (or will be) solved from: a restarted coordinator rebuilds the same governor reference from
    them and indexes it by the agent's step; ``plan_*`` is the plan the agent holds (its start step
    and inputs; -1 and zeros when none), a warm start for the rebuilt MPC.
    """

    TYPE_ID: ClassVar[int] = 11
    header: Header
    source: int              # what it applied last: 0 fresh, 1 buffered plan, 2 fallback, -1 nothing yet
    lost_for: float          # seconds since its coordinator was lost (0: following a live one)
    incarnation: str         # the coordinator incarnation it follows ("" none)
    has_law: bool            # it holds a validated FallbackLaw
    region: int              # its state in the law's level sets: 2 robust, 1 nominal only, 0 outside, -1 no law
    join_step: int
    join_x: np.ndarray       # (d,)
    plan_id: int
    plan_start: int
    u_plan: np.ndarray       # (N, m)
    fallback_steps: int
    stalls: int              # times its own process was frozen past a tick (its clock re-anchored)


@dataclass(frozen=True)
class FinalAck:
    """Coordinator -> agent (``cmd/<id>``): its final observation (step ``header.step``) has been taken; the
    agent may close its session (it waits for this at most ``runtime.lease`` seconds)."""

    TYPE_ID: ClassVar[int] = 12
    header: Header
    incarnation: str


@dataclass(frozen=True)
class ObservationBatch:
    """Host -> coordinator (``obsb/<host>``, issue #22): the observations of several agents of one host in one
    message, one column per :class:`Observation` field (``agents`` their ids joined by ``,``; ``seqs``,
    ``steps`` and ``send_times`` each agent's own header; ``final`` 0/1). :meth:`rows` gives each agent's
    :class:`Observation` exactly as it would have sent it alone. All agents of one batch share ``d`` and ``m``.
    An option of protocol v2 (``runtime.host_messages``): a coordinator that does not know the type drops it."""

    TYPE_ID: ClassVar[int] = 14
    header: Header                 # sender: the host's name
    agents: str
    seqs: np.ndarray               # (k,)
    steps: np.ndarray              # (k,)
    send_times: np.ndarray         # (k,)
    x: np.ndarray                  # (k, d)
    u_a: np.ndarray                # (k, m)
    applied_plan_id: np.ndarray    # (k,)
    applied_index: np.ndarray      # (k,)
    applied_u_m: np.ndarray        # (k, m)
    applied_source: np.ndarray     # (k,)
    final: np.ndarray              # (k,) 0/1

    @staticmethod
    def of(header: Header, observations: "list[Observation]") -> "ObservationBatch":
        o = observations
        col = lambda f: np.array([f(v) for v in o], float)  # noqa: E731
        return ObservationBatch(header, ",".join(v.header.sender for v in o), col(lambda v: v.header.seq),
                                col(lambda v: v.header.step), col(lambda v: v.header.send_time),
                                np.stack([v.x for v in o]), np.stack([v.u_a for v in o]),
                                col(lambda v: v.applied_plan_id), col(lambda v: v.applied_index),
                                np.stack([v.applied_u_m for v in o]), col(lambda v: v.applied_source),
                                col(lambda v: v.final))

    def rows(self) -> "tuple[Observation, ...]":
        h = self.header
        ids = self.agents.split(",") if self.agents else []
        return tuple(Observation(Header(h.version, h.run_id, a, int(self.seqs[i]), int(self.steps[i]),
                                        float(self.send_times[i])), self.x[i], self.u_a[i],
                                 int(self.applied_plan_id[i]), int(self.applied_index[i]), self.applied_u_m[i],
                                 int(self.applied_source[i]), bool(self.final[i]))
                     for i, a in enumerate(ids))


@dataclass(frozen=True)
class CommandBatch:
    """Coordinator -> host (``cmdb/<host>``, issue #22): the commands of one tick for several agents of one
    host, one column per :class:`Command` field (``header.step`` the largest start step). :meth:`rows` gives
    each agent's :class:`Command` as it would have been sent alone (its header's step: its start step)."""

    TYPE_ID: ClassVar[int] = 15
    header: Header
    incarnation: str
    agents: str
    plan_ids: np.ndarray     # (k,)
    start_steps: np.ndarray  # (k,)
    u_plan: np.ndarray       # (k, N, m)
    x_plan: np.ndarray       # (k, N+1, d)
    x_ref: np.ndarray        # (k, d)
    u_ref: np.ndarray        # (k, m)
    ok: np.ndarray           # (k,) 0/1
    solve_ms: np.ndarray     # (k,)
    predicted: np.ndarray    # (k,) 0/1

    @staticmethod
    def of(header: Header, incarnation: str, agents: "list[str]", commands: "list[Command]") -> "CommandBatch":
        c = commands
        col = lambda f: np.array([f(v) for v in c], float)  # noqa: E731
        return CommandBatch(header, incarnation, ",".join(agents), col(lambda v: v.plan_id),
                            col(lambda v: v.start_step), np.stack([v.u_plan for v in c]),
                            np.stack([v.x_plan for v in c]), np.stack([v.x_ref for v in c]),
                            np.stack([v.u_ref for v in c]), col(lambda v: v.ok), col(lambda v: v.solve_ms),
                            col(lambda v: v.predicted))

    def rows(self) -> "tuple[tuple[str, Command], ...]":
        h = self.header
        ids = self.agents.split(",") if self.agents else []
        return tuple((a, Command(Header(h.version, h.run_id, h.sender, h.seq, int(self.start_steps[i]), h.send_time),
                                 self.incarnation, int(self.plan_ids[i]), int(self.start_steps[i]), self.u_plan[i],
                                 self.x_plan[i], self.x_ref[i], self.u_ref[i], bool(self.ok[i]),
                                 float(self.solve_ms[i]), bool(self.predicted[i])))
                     for i, a in enumerate(ids))


MESSAGE_TYPES: tuple[type, ...] = (Observation, Command, AgentTelemetry, AgentInfo, DesignInfo,
                                   CoordinatorTelemetry, LinkTelemetry, Event, Envelope, FallbackLaw, AgentStatus,
                                   FinalAck, CoordinatorTick, ObservationBatch, CommandBatch)

