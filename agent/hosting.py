"""What a host (:mod:`agent.host`) needs of each agent node it drives: when the node next has
something to do, one non-blocking turn, and the step it left pending.

A hosted node (``batched``) does not apply a step when its window closes: it leaves it pending
(``_pending``) and does nothing more until the host has applied it (:meth:`Hosted.apply`), so that
the host can apply the pending steps of many agents in one vectorized call
(:func:`agent.core.step_batch`). Each node keeps its own state, engine, buffer, gate, record and
state file, publishes on its own keys and reads its own inbox: hosting changes when a step's
arithmetic runs, not what any agent does or sees. What blocks in :meth:`agent.node.AgentNode.run`
(a window without deadline waiting ``coordinator_timeout`` for its command; staying, after the last
step, until the coordinator has taken the final observation) is a due time here.

A mixin of :class:`agent.node.AgentNode`.
"""

from __future__ import annotations

import queue

from agent.core import AgentState, StepOutput
from agent.engine import Pending


class Hosted:
    """Methods of the agent node that its host calls (see the module docstring)."""

    def due(self, timeout: float) -> float | None:
        """Monotonic time at which :meth:`service` has something to do without a message (None: only a
        message can move this node; ``timeout``: the coordinator's silence while a window has no deadline)."""
        if self._pending is not None:
            return None
        now = self._monotonic()
        if self.done:
            return None if self.finished else self._done_at + self.exp.runtime.lease
        t = self.engine.step
        if self._open is None:
            return now + max(0.0, self.clock.until(self.clock.tick_at(t)))
        deadline = self._deadline(t)
        if deadline is not None:
            return now + max(0.0, self.clock.until(deadline))
        if self.coordinator_lost:  # paced at dt of wall time per step (lockstep without a coordinator)
            return self._opened_at + self.exp.dt
        return self._heard_at + timeout

    @property
    def finished(self) -> bool:
        """Done and nothing left to wait for: the coordinator took the final observation, is lost, or has
        not answered within the lease (what :meth:`agent.node.AgentNode.run` waits for after the last step)."""
        if not self.done:
            return False
        return (self.final_acked or self.coordinator_lost
                or self._monotonic() >= (self._done_at or 0.0) + self.exp.runtime.lease)

    def service(self, timeout: float) -> None:
        """One non-blocking turn: what the inbox holds and what is due (:meth:`poll` before the last step,
        the final acknowledgement after it); a window without deadline silent for ``timeout`` loses the
        coordinator, as the blocking loop does."""
        if not self.done:
            self.poll()
            t = self.engine.step
            if (not self.done and self._pending is None and self._open is not None and self._deadline(t) is None
                    and not self.coordinator_lost and self._monotonic() - self._heard_at >= timeout):
                self._lose(f"no command for step {t} within {timeout:g} s")
            return
        while not self.finished:
            try:
                key, payload = self.inbox.get_nowait()
            except queue.Empty:
                return
            self._on_message(key, payload)

    def take_pending(self) -> Pending | None:
        """The step this node left pending, chosen (:meth:`agent.engine.AgentEngine.prepare`), or None."""
        if self._pending is None:
            return None
        received, missed = self._pending
        return self.engine.prepare(received=received, deadline_missed=missed)

    def apply(self, pending: Pending, state: AgentState, out: StepOutput) -> None:
        """The host has stepped ``pending``: record it and go on as an unhosted node does after a step."""
        self._pending = None
        self._closed(self.engine.complete(pending, state, out))
