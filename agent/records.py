"""An agent's record and restart state (issue #20): every step streamed to its record piece before its
state file is rewritten (so a record always reaches the resume point), the state file a restarted
agent resumes from (step, state, learned ``K``, its join), its counters.

A mixin of :class:`agent.node.AgentNode`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from agent.engine import agent_arrays

META_PERIOD_S = 1.0    # a streamed record's counters are rewritten this often (a host of n agents: n x 20 ms)


class Records:
    """Methods of the agent node about its record and state file (see the module docstring)."""

    def resume(self) -> bool:
        """Restore ``(step, x, K)`` from the state file of an earlier incarnation, if there is one."""
        if self.state_file is None or not self.state_file.exists():
            return False
        with np.load(self.state_file) as z:
            K, x, step, last_u_m = z["K"], z["x"], int(z["step"]), z["last_u_m"]
            join = (int(z["join_step"]), z["join_x"]) if "join_x" in z.files else (None, None)
        try:
            self.engine.restore(step, x, K, last_u_m, *join)
        except ValueError as exc:
            raise ValueError(f"{self.state_file}: {exc}") from None
        self.log("info", f"resumed at step {step} with the learned weights of {self.state_file}")
        return True

    def _persist(self) -> None:
        if self.state_file is None:
            return
        import io

        from cmda.records import atomic_write_bytes

        b = io.BytesIO()
        np.savez(b, **self.engine.snapshot())
        atomic_write_bytes(self.state_file, b.getvalue())

    def _record(self) -> None:
        """Stream the step's row (before the state file: the record always reaches the resume point)."""
        for row in self.engine.take_rows():
            self.recorder.append(row)
        if self.recorder.directory is not None:
            self.recorder.flush()
            if self._monotonic() - self._meta_at >= self.meta_period:
                self.recorder.write_meta(self.counters())
                self._meta_at = self._monotonic()

    def arrays(self) -> dict[str, np.ndarray]:
        """This incarnation's record (read back from its piece when streamed)."""
        return agent_arrays(self.recorder.read()[0], self.exp.dt)

    def counters(self) -> dict[str, Any]:
        c = self.engine.counters()
        return {"agent": self.sender, "steps": c["steps"], "deadline_misses": c["deadline_misses"],
                "commands_missed": c["commands_missed"], "plan_steps": c["plan_steps"],
                "fallback_steps": c["fallback_steps"], "saturated_steps": c["saturated_steps"],
                "nonfinite_inputs": c["nonfinite_inputs"],
                "decode_errors": self.decode_errors, "rejected": dict(self.rejected),
                "incarnation": {"followed": self.gate.current, "switches": self.gate.switches,
                                "retired": sorted(self.gate.retired), "term": self.gate.term,
                                "served_by": list(self.served_by)},
                "round_trip_ms": c["round_trip_ms"], "coordinator_lost": self.coordinator_lost,
                "coordinator_losses": self.losses, "lost_s": round(self.lost_total + (
                    self._monotonic() - self.lost_since if self.lost_since is not None else 0.0), 3),
                "stalls": self.stalls, "fallback_law": self.engine.law is not None,
                "resumed_from": c["resumed_from"], "events": self.events,
                "links": {"up": self.uplink.counters()} if self.uplink is not None else {}}

    def save(self, directory: Path) -> None:
        self.recorder.save(directory, self.counters())
        if self.uplink is not None:
            from cmda.transport.emulated import save_traces

            save_traces(directory, [self.uplink])
