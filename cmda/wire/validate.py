"""The one gate every node passes its input through: decode, then check, or reject with a reason.

Two stages, both raising a :class:`cmda.wire.codec.DecodeError` whose :func:`reason` names why, so
that a node drops the message and counts it per reason (``cmda.node.base.NodeBase.reject``):

1. :func:`accept` bounds the payload's size *before* decoding (an oversized payload is never
   decoded, so it never allocates), decodes it (magic, type, protocol version, exact length:
   :mod:`cmda.wire.codec`) and checks what the codec cannot: the message type the receiver expects
   on that key, the run id, the sender the key names, and a well-formed header (sender id,
   ``seq >= 1``, ``step >= 0``, a finite send time).
2. :func:`check_command`, :func:`check_observation` and :func:`check_envelope` check a decoded
   message against what the scenario allows between one agent and the coordinator
   (:class:`Shapes`: ``d``, ``m``, the horizon ``N``): every array's shape, every number finite,
   enumerations and indices in range, identifiers well formed, and the step within a window of
   the receiver's own step (``window=(lo, hi)``, inclusive, None: unbounded on that side).

The size bounds are exact upper bounds of a legitimate encoding (:meth:`Shapes.command_bytes` for
an ``N x m`` plan, ...), so the same numbers also bound what the Zenoh router accepts per key
(``cmda.transport.security``). Nothing here reads a clock or the scenario: the receiver passes
its own step and the shapes in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from cmda.wire import codec, keys
from cmda.wire.codec import DecodeError
from cmda.wire.messages import AgentStatus, Command, Envelope, FallbackLaw, Header, Observation

M = TypeVar("M")

__all__ = ["BadHeader", "BadIncarnation", "BadValue", "DecodeError", "MAX_COPIES", "NonFinite", "OutOfWindow",
           "Oversized", "Rejected", "Shapes", "WrongRun", "WrongSender", "WrongShape", "WrongType", "accept",
           "check_command", "check_envelope", "check_fallback_law", "check_observation", "check_status", "reason"]

MAX_COPIES = 16  # copies of one message an emulated link may deliver (duplication); more is not a legitimate Envelope


class Rejected(DecodeError):
    """A message that decodes but is not acceptable here."""

    reason = "invalid"


class WrongType(Rejected):
    reason = "wrong-type"


class WrongRun(Rejected):
    reason = "wrong-run"


class WrongSender(Rejected):
    reason = "wrong-sender"


class Oversized(Rejected):
    """Larger than any legitimate message of its kind (checked before decoding)."""

    reason = "oversized"


class BadHeader(Rejected):
    reason = "bad-header"


class WrongShape(Rejected):
    reason = "wrong-shape"


class NonFinite(Rejected):
    reason = "non-finite"


class BadValue(Rejected):
    """An enumeration, index, identifier or count out of its range."""

    reason = "bad-value"


class BadIncarnation(Rejected):
    reason = "bad-incarnation"


class OutOfWindow(Rejected):
    """A step outside the window of the receiver's own step (far future, or too old to use)."""

    reason = "step-window"


def reason(exc: DecodeError) -> str:
    """The counter name of a rejection (``undecodable`` for what the codec refused)."""
    return getattr(exc, "reason", "undecodable")


# --------------------------------------------------------------------------- sizes

_MAX_ID = 64                                     # keys._CHUNK: run ids and node ids
_HEADER_BYTES = 3 + 8 + (2 + _MAX_ID) * 2 + 8 * 3  # magic + type, version, run id, sender, seq, step, time


def _array_bytes(*shape: int) -> int:
    return 1 + 4 * len(shape) + 8 * math.prod(shape)


@dataclass(frozen=True)
class Shapes:
    """What a legitimate message between one agent and the coordinator looks like (from the scenario)."""

    d: int        # state dimension
    m: int        # input dimension
    horizon: int  # N: a plan is N x m, its predicted states (N+1) x d

    @property
    def command_bytes(self) -> int:
        """The largest encoded :class:`Command` (an ``N x m`` plan)."""
        d, m, N = self.d, self.m, self.horizon
        return (_HEADER_BYTES + (2 + 16) + 8 + 8 + _array_bytes(N, m) + _array_bytes(N + 1, d) + _array_bytes(d)
                + _array_bytes(m) + 1 + 8 + 1)

    @property
    def observation_bytes(self) -> int:
        """The largest encoded :class:`Observation`."""
        return _HEADER_BYTES + _array_bytes(self.d) + 2 * _array_bytes(self.m) + 8 * 3 + 1

    def fallback_law_bytes(self, reference_steps: int) -> int:
        """The largest encoded :class:`FallbackLaw` with a reference of at most ``reference_steps`` inputs."""
        d, m, n = self.d, self.m, reference_steps
        return _HEADER_BYTES + (2 + 16) + _array_bytes(d) + _array_bytes(m) + _array_bytes(m, d) \
            + _array_bytes(d, d) + 16 + 8 + _array_bytes(n + 1, d) + _array_bytes(n, m)

    @property
    def status_bytes(self) -> int:
        """The largest encoded :class:`AgentStatus`."""
        d, m, N = self.d, self.m, self.horizon
        return _HEADER_BYTES + 8 + 8 + (2 + 16) + 1 + 8 + 8 + _array_bytes(d) + 16 + _array_bytes(N, m) + 16

    @staticmethod
    def envelope_bytes(inner: int) -> int:
        """The largest encoded :class:`Envelope` around a message of at most ``inner`` bytes."""
        return _HEADER_BYTES + 2 + _MAX_ID + 8 + _array_bytes(MAX_COPIES) + 4 + inner


# --------------------------------------------------------------------------- stage 1: decode


def _check_header(h: Header) -> None:
    if not keys.is_id(h.sender):
        raise BadHeader(f"sender: expected 1-64 characters of [A-Za-z0-9_-], got {h.sender[:80]!r}")
    if h.seq < 1 or h.step < 0:
        raise BadHeader(f"seq and step: expected seq >= 1 and step >= 0, got seq {h.seq} and step {h.step}")
    if not math.isfinite(h.send_time):
        raise BadHeader(f"send time: expected a finite number, got {h.send_time!r}")


def accept(payload: bytes, *, expect: type[M] | tuple[type, ...], run_id: str | None,
           sender: str | None = None, max_bytes: int | None = None) -> M:
    """Decode ``payload`` and check it; raises :class:`DecodeError` (a :class:`Rejected` subclass if it decoded).

    ``expect``: the accepted message type(s); ``run_id``: the receiver's run (None: any);
    ``sender``: the sender the key expression names (None: any); ``max_bytes``: the largest
    legitimate payload on this key (checked before decoding; None: no bound).
    """
    if max_bytes is not None and len(payload) > max_bytes:
        raise Oversized(f"size: expected at most {max_bytes} bytes, got {len(payload)}")
    msg = codec.decode(payload)
    if not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else " or ".join(t.__name__ for t in expect)
        raise WrongType(f"message type: expected {names}, got {type(msg).__name__}")
    hdr = msg.header  # type: ignore[attr-defined]
    if run_id is not None and hdr.run_id != run_id:
        raise WrongRun(f"run id: expected {run_id!r}, got {hdr.run_id[:80]!r}")
    if sender is not None and hdr.sender != sender:
        raise WrongSender(f"sender: expected {sender!r} (the key's), got {hdr.sender[:80]!r}")
    _check_header(hdr)
    return msg  # type: ignore[return-value]


# --------------------------------------------------------------------------- stage 2: against the scenario

Window = tuple[int | None, int | None]


def _shape(name: str, a: np.ndarray, *shape: int) -> None:
    if a.shape != shape:
        raise WrongShape(f"{name}: expected shape {shape}, got {a.shape}")


def _finite(name: str, *values: np.ndarray | float) -> None:
    for v in values:
        if not np.all(np.isfinite(v)):
            raise NonFinite(f"{name}: expected finite numbers, got {np.asarray(v).ravel()[:4]!r}...")


def _window(what: str, step: int, window: Window) -> None:
    lo, hi = window
    if (lo is not None and step < lo) or (hi is not None and step > hi):
        raise OutOfWindow(f"{what}: expected a step in [{lo if lo is not None else '-inf'}, "
                          f"{hi if hi is not None else 'inf'}] (the receiver's window), got {step}")


def check_command(cmd: Command, shapes: Shapes, *, window: Window = (None, None)) -> Command:
    """A command for this agent: an ``N x m`` plan of finite numbers for a step within ``window``."""
    s = shapes
    if not keys.is_incarnation(cmd.incarnation):
        raise BadIncarnation(f"incarnation: expected 16 lowercase hex digits, got {cmd.incarnation[:40]!r}")
    _shape("u_plan", cmd.u_plan, s.horizon, s.m)
    _shape("x_plan", cmd.x_plan, s.horizon + 1, s.d)
    _shape("x_ref", cmd.x_ref, s.d)
    _shape("u_ref", cmd.u_ref, s.m)
    _finite("command", cmd.u_plan, cmd.x_plan, cmd.x_ref, cmd.u_ref, cmd.solve_ms)
    if cmd.plan_id != cmd.start_step or cmd.start_step < 0 or cmd.start_step != cmd.header.step or cmd.solve_ms < 0:
        # plan_id == start_step: the plan's order is its step's, so the step window bounds it too (a plan_id far
        # ahead of the agent cannot make every later plan look stale)
        raise BadValue(f"plan: expected plan_id == start_step == header step >= 0 and solve_ms >= 0, got "
                       f"plan_id {cmd.plan_id}, start_step {cmd.start_step} (header {cmd.header.step}), "
                       f"solve_ms {cmd.solve_ms}")
    if cmd.term < 0:
        raise BadValue(f"term: expected a fencing token >= 0, got {cmd.term}")
    _window("command", cmd.start_step, window)
    return cmd


def check_observation(obs: Observation, shapes: Shapes, *, window: Window = (0, None)) -> Observation:
    """An observation of this agent: ``x`` of length ``d``, ``u^a`` and the acknowledged ``u^m`` of length
    ``m``, all finite; the acknowledgement in range; its step within ``window``."""
    s = shapes
    _shape("x", obs.x, s.d)
    _shape("u_a", obs.u_a, s.m)
    _shape("applied_u_m", obs.applied_u_m, s.m)
    _finite("observation", obs.x, obs.u_a, obs.applied_u_m)
    if obs.applied_source not in (-1, 0, 1, 2) or obs.applied_plan_id < -1 \
            or not -1 <= obs.applied_index < s.horizon:
        raise BadValue(f"acknowledgement: expected source in -1..2, plan id >= -1 and index in -1..{s.horizon - 1}, "
                       f"got {obs.applied_source}, {obs.applied_plan_id} and {obs.applied_index}")
    _window("observation", obs.header.step, window)
    return obs


def check_envelope(env: Envelope, link: str, *, max_payload: int, window: Window = (None, None)) -> Envelope:
    """An emulated link's envelope on ``link``: at most :data:`MAX_COPIES` finite, non-negative arrival
    times, a payload (only when a copy survives) of at most ``max_payload`` bytes, its step within ``window``."""
    if env.link != link:
        raise BadValue(f"link: expected {link!r}, got {env.link[:80]!r}")
    k = env.deliver_at.shape
    if len(k) != 1 or k[0] > MAX_COPIES:
        raise WrongShape(f"deliver_at: expected shape (k,) with k <= {MAX_COPIES}, got {k}")
    _finite("deliver_at", env.deliver_at)
    if np.any(env.deliver_at < 0):
        raise BadValue(f"deliver_at: expected times >= 0, got {env.deliver_at[:4]!r}")
    if (k[0] == 0) != (len(env.payload) == 0) or len(env.payload) > max_payload:
        raise BadValue(f"payload: expected 1..{max_payload} bytes with copies and none without, got "
                       f"{len(env.payload)} bytes for {k[0]} copies")
    _window("envelope", env.header.step, window)
    return env


def check_fallback_law(law: FallbackLaw, shapes: Shapes) -> FallbackLaw:
    """A fallback law for this agent: shapes, finite numbers, a symmetric positive definite ``P`` and
    levels ``0 <= level_robust <= level_nominal``. (Whether it stabilises the agent's own model is
    the agent's check: :func:`agent.fallback.check`.)"""
    s = shapes
    if not keys.is_incarnation(law.incarnation):
        raise BadIncarnation(f"incarnation: expected 16 lowercase hex digits, got {law.incarnation[:40]!r}")
    _shape("x_e", law.x_e, s.d)
    _shape("u_e", law.u_e, s.m)
    _shape("K", law.K, s.m, s.d)
    _shape("P", law.P, s.d, s.d)
    if law.x_ref.ndim != 2 or law.u_ref.ndim != 2 or law.x_ref.shape[1:] != (s.d,) or law.u_ref.shape[1:] != (s.m,) \
            or law.x_ref.shape[0] != law.u_ref.shape[0] + 1 or law.ref_offset < 0:
        raise WrongShape(f"reference: expected (n+1, {s.d}) states and (n, {s.m}) inputs from a step >= 0, got "
                         f"{law.x_ref.shape} and {law.u_ref.shape} from {law.ref_offset}")
    _finite("fallback law", law.x_e, law.u_e, law.K, law.P, law.level_nominal, law.level_robust, law.x_ref,
            law.u_ref)
    if not 0 <= law.level_robust <= law.level_nominal:
        raise BadValue(f"levels: expected 0 <= level_robust <= level_nominal, got {law.level_robust!r} and "
                       f"{law.level_nominal!r}")
    if not np.allclose(law.P, law.P.T, rtol=1e-9, atol=0) or np.min(np.linalg.eigvalsh(law.P)) <= 0:
        raise BadValue("P: expected a symmetric positive definite matrix")
    return law


def check_status(st: AgentStatus, shapes: Shapes, *, window: Window = (0, None)) -> AgentStatus:
    """An agent's status: shapes, finite numbers, enumerations in range, its steps within ``window``."""
    s = shapes
    _shape("join_x", st.join_x, s.d)
    _shape("u_plan", st.u_plan, s.horizon, s.m)
    _finite("status", st.join_x, st.u_plan, st.lost_for)
    if st.incarnation and not keys.is_incarnation(st.incarnation):
        raise BadIncarnation(f"incarnation: expected '' or 16 lowercase hex digits, got {st.incarnation[:40]!r}")
    if (st.source not in (-1, 0, 1, 2) or st.region not in (-1, 0, 1, 2) or st.lost_for < 0
            or not 0 <= st.join_step <= st.header.step or st.plan_id < -1 or st.plan_start < -1
            or st.plan_start > st.header.step or st.fallback_steps < 0 or st.stalls < 0):
        raise BadValue(f"status: expected source and region in -1..2, lost_for >= 0, 0 <= join_step <= step, "
                       f"plan ids >= -1 and counters >= 0, got source {st.source}, region {st.region}, lost_for "
                       f"{st.lost_for:.3g}, join_step {st.join_step} (step {st.header.step}), plan {st.plan_id} "
                       f"from {st.plan_start}")
    _window("status", st.header.step, window)
    return st
