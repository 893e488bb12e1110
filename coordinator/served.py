"""What the coordinator keeps per agent, and its membership rules (issue #20). No I/O.

An agent is *served* from its join until it has finished (its final observation). Losing it
(liveliness token gone, a stall past the lease) does not end it: it is re-admitted when it comes
back. It is *given up* only by the scenario's timeouts (``runtime.join_timeout`` for an agent that
never joined, ``runtime.rejoin_timeout`` for one lost that long), or *failed* when its controller
cannot be designed (governor infeasible): neither ends the service of the others.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from coordinator.controller import AgentController, Joined
from coordinator.mpc import MpcResult

KEPT = 4096  # recent solve and step times kept for the node's own percentiles


class Served:
    def __init__(self, ctrl: AgentController):
        self.ctrl = ctrl
        self.joined: Joined | None = None
        self.last_result: MpcResult | None = None  # the MPC's last result: handed back as its warm start
        self.mpc_failures = 0                  # solves that returned ok=False (the shifted previous plan)
        self.mpc_retries = 0                   # solves that needed more than one attempt (coordinator.mpc.retry)
        self.done = False
        self.lost = False
        self.lost_since: float | None = None   # monotonic time it was lost
        self.lost_total = 0.0                  # seconds lost over the run
        self.losses = 0
        self.given_up: str | None = None       # why the coordinator stopped waiting for it
        self.failed: str | None = None         # why its controller could not be designed
        self.join: tuple[int, np.ndarray] | None = None  # (join step, state) the agent reported (AgentStatus)
        self.rebuilt = False                   # joined mid-run from the agent's report (a restarted coordinator)
        self.report_wait: float | None = None  # since when a mid-run observation waits for the agent's report
        self.law_sent = 0
        self.last_seen = 0.0
        self.last_step = -1
        self.last_seq = 0
        self.served_at = 0.0                   # monotonic time of the last observation served
        self.served_order = 0                  # when, in the coordinator's order of service (0: never served)
        self.superseded = 0                    # observations dropped because a newer one was waiting
        self.late = 0                          # observations dropped: past their deadline in an overloaded tick
        self.deferred = 0                      # observations not served: an overloaded tick (coordinator.ticks)
        self.tardy = 0                         # observations served past their deadline (a tick not overloaded)
        self.cost_s: float | None = None       # what serving it costs, recent mean [s] (the tick scheduler's)
        self.solves = 0                        # (every served step is in the record; these are recent windows)
        self.solve_ms: deque[float] = deque(maxlen=KEPT)
        self.step_ms: deque[float] = deque(maxlen=KEPT)
        self.observations_missed = 0
        self.x_hat: np.ndarray | None = None   # state used at the last step (received or predicted)
        self.u_a = None                        # last reported adaptive component
        self.u_m = None                        # first element of the last command sent
        self.acked = {"fresh": 0, "plan": 0, "fallback": 0}  # in-band acks: what the agent applied at t-1

    @property
    def finished(self) -> bool:
        """Nothing more will be served: done, given up or failed."""
        return self.done or self.given_up is not None or self.failed is not None

    @property
    def active(self) -> bool:
        return self.joined is not None and not (self.finished or self.lost)

    def lose(self, now: float) -> None:
        if not self.lost:
            self.lost, self.lost_since = True, now
            self.losses += 1

    def back(self, now: float) -> float:
        """It came back: re-admitted (also after being given up); returns how long it was lost [s]."""
        gone = now - self.lost_since if self.lost_since is not None else 0.0
        self.lost, self.lost_since = False, None
        self.lost_total += gone
        self.given_up = None
        return gone


@dataclass(frozen=True)
class Timeouts:
    join: float             # an agent that never joined is given up after this long [s]
    rejoin: float           # a lost agent is given up after this long [s]
    run: float | None       # the whole run [s]; None: no limit


def give_up_reason(s: Served, now: float, started: float, t: Timeouts) -> str | None:
    """Why the coordinator stops waiting for ``s`` now (None: it keeps waiting)."""
    if s.finished:
        return None
    if s.joined is None and s.last_seen == 0.0 and now - started > t.join:
        return f"never joined within runtime.join_timeout = {t.join:g} s"
    if s.lost and s.lost_since is not None and now - s.lost_since > t.rejoin:
        return f"lost for longer than runtime.rejoin_timeout = {t.rejoin:g} s"
    return None


def warm_start(plan_start: int, u_plan: np.ndarray, step: int, x: np.ndarray, model) -> MpcResult | None:
    """A warm start for a rebuilt MPC from the plan an agent holds (``u_plan`` from ``plan_start``): the
    result the MPC would have returned at ``step - 1`` (so that its shift is the held plan at ``step``),
    its states rolled out with the nominal model from ``x``. None when the plan does not cover ``step - 1``."""
    i = step - 1 - plan_start
    N = u_plan.shape[0]
    if plan_start < 0 or not 0 <= i < N:
        return None
    u = np.concatenate([u_plan[i:], np.repeat(u_plan[-1:], i, axis=0)], axis=0)
    xs = [np.asarray(x, float)]
    for k in range(N):
        xs.append(model.step(xs[-1], u[min(k + 1, N - 1)]))
    return MpcResult(u, np.asarray([xs[0], *xs[:-1]]), True, "warm start from the agent's held plan", 0.0, 0)
