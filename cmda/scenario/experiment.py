"""The resolved experiment: frozen, fully numeric, built once when a scenario is loaded.

Everything downstream (the coordinator's design, the nodes, the report, the sweep) reads
these objects; none of them converts raw configuration again. Arrays are read-only.

``AgentSpec.W`` is the truth: only the agent's plant (and the report, which grades the run)
reads it. What the coordinator may know of an agent is in :class:`coordinator.design.NominalAgent`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Union

import numpy as np

from cmda.models import DEFAULT_TERMINAL, Box, Features, Model
from netem.config import LinkConfig

# Physical ranges shared by the scenario's validation (cmda.scenario.resolve) and the design
# (coordinator.design), docs/reliability.md "Scenario files":
# Only the ratios of a problem's weights matter (scaling them all changes no solution); its solvers work in
# double precision (2.2e-16), where a cost Hessian of condition number k resolves the input to about
# k * 2.2e-16: weights spread over more than 12 decades leave under 4 significant digits of the plan.
MAX_WEIGHT_SPREAD = 1e12
# An adaptation gain below this moves the weights K by under 1e-4 of the error over the longest run
# (1e8 steps): adaptation is off in effect (run with --no-adapt instead). It bounds lambda_min(Gamma) and
# the law's normalised gain ||phi||^2 / (epsilon + ||phi||^2) <= delta_phi^2 / epsilon.
MIN_ADAPTATION_GAIN = 1e-12


@dataclass(frozen=True, eq=False)
class MpcSettings:
    """The tracking MPC of one agent, in its own dimensions (``Qf`` None: the LQR/DARE weight).

    ``solver`` is resolved (never ``auto``): ``daqp`` | ``osqp`` (linear models) | ``ipopt`` | ``sqp`` | ``rti``.
    """

    horizon: int
    Q: np.ndarray
    R: np.ndarray
    Qf: np.ndarray | None
    beta: float
    max_iter: int
    solver: str = "sqp"
    terminal: str = DEFAULT_TERMINAL  # equilibrium: beta ||x_N - x_e||^2_Qf (paper) | reference: about x^r_{t+N}
    retry_max_iter: int = 200      # iteration limit of the cold retries (coordinator.mpc.retry)
    time_budget_ms: float | None = None  # per-solve budget of sqp/rti (None: none)


@dataclass(frozen=True, eq=False)
class GovernorSettings:
    """The offline reference governor of one agent."""

    horizon: int
    Q: np.ndarray
    R: np.ndarray
    max_horizon: int | None


@dataclass(frozen=True, eq=False)
class GivenTightening:
    """``X_r`` and ``U_r`` given in the scenario."""

    X_r: Box
    U_r: Box

    mode = "given"


@dataclass(frozen=True, eq=False)
class AutoTightening:
    """Remark-1 tube from ``w_bound`` (linear models); ``Q``/``R`` None: the MPC's weights."""

    alpha: float
    Q: np.ndarray | None
    R: np.ndarray | None

    mode = "auto"


@dataclass(frozen=True, eq=False)
class NoTightening:
    """``X_r = X`` and ``U_r = U'``."""

    mode = "none"


Tightening = Union[GivenTightening, AutoTightening, NoTightening]


@dataclass(frozen=True)
class RestartPolicy:
    """How ``cmda run`` restarts a crashed node: up to ``max_restarts`` times, after ``backoff`` seconds
    doubling up to ``backoff_max``."""

    max_restarts: int = 3
    backoff: float = 0.5
    backoff_max: float = 8.0

    def wait(self, restarts_so_far: int) -> float:
        return min(self.backoff * 2.0 ** restarts_so_far, self.backoff_max)


@dataclass(frozen=True)
class RuntimePolicy:
    """How the nodes behave on the wire (deadline as a fraction of ``dt``, fallback, buffer) and the
    timeouts of membership (docs/reliability.md: lease <= coordinator_timeout, join_timeout,
    rejoin_timeout)."""

    deadline: float = 0.5
    fallback: str = "feedback"        # feedback | zero | hold | adaptive-only
    plan_buffer: bool = True
    observation_policy: str = "predict"  # predict | hold
    coordinator_timeout: float = 10.0
    lease: float = 2.0                # Zenoh lease [s] of every node's session
    run_timeout: float | None = None  # the coordinator's limit for the whole run [s]; None: none
    join_timeout: float = 60.0        # an agent that never joined is given up after this long [s]
    rejoin_timeout: float = 60.0      # a lost agent is given up after this long [s]
    restart: RestartPolicy = RestartPolicy()
    plan_feedback: bool = True        # plan elements applied about their planned state (agent/buffer.py)
    agents_per_process: int | None = None  # cmda run: agents per agent process (None: auto, cmda.harness.packing)
    host_messages: bool = False       # hosts send/receive one batched message per turn (docs/protocol.md)
    shards: int = 1                   # cmda run: coordinator processes (cmda.harness.shards)


@dataclass(frozen=True)
class VerdictPolicy:
    """Thresholds of a run's verdict (``ok`` | ``degraded`` | ``failed``, :mod:`cmda.harness.verdict`)."""

    state_tolerance: float = 1e-6
    divergence_margin: float = 0.5
    mpc_failure_rate: float = 0.0
    deadline_miss_rate: float = 0.05
    degrade_on_lost: bool = True


@dataclass(frozen=True)
class Signal:
    """The name, description and unit of one state, input or feature (text for axes and tables).

    ``given`` is False for a default (``x1``, ``u1``, ``phi1``: the scenario named none).
    """

    name: str
    label: str = ""
    unit: str = ""
    given: bool = True


@dataclass(frozen=True)
class Signals:
    """An agent's names: one :class:`Signal` per state, input and feature, in order."""

    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    features: tuple[Signal, ...]

    @staticmethod
    def defaults(d: int, m: int, q: int) -> Signals:
        """``x1..xd``, ``u1..um``, ``phi1..phiq`` without unit (what a scenario without ``names`` gets)."""
        return Signals(tuple(Signal(f"x{i + 1}", given=False) for i in range(d)),
                       tuple(Signal(f"u{i + 1}", given=False) for i in range(m)),
                       tuple(Signal(f"phi{i + 1}", given=False) for i in range(q)))


@dataclass(frozen=True, eq=False)
class AgentSpec:
    """One agent, resolved: its model, features, sets, truth ``W`` and controller settings."""

    id: str
    index: int
    x0: np.ndarray
    W: np.ndarray
    w_bound: float
    model: Model
    features: Features
    X: Box
    U: Box
    x_e: np.ndarray
    u_e: np.ndarray
    mpc: MpcSettings
    governor: GovernorSettings
    tightening: Tightening
    links: tuple[LinkConfig, LinkConfig] | None = None  # (uplink, downlink) or no emulation
    signals: Signals | None = None  # names and units (None: the defaults, see :func:`signals_of`)


@dataclass(frozen=True, eq=False)
class Coupling:
    """A coupling between agents (issue #27), resolved: ``kind`` is ``input_budget`` (``total``),
    ``separation`` (``C``, ``d_min``, ``pairs``) or ``formation`` / ``consensus`` (``C``, ``weight``,
    ``offsets`` per agent, ``pairs``). ``agents``: the ids it couples, in scenario order; ``pairs``:
    index pairs into ``agents``. Solved by coordinator.coupling."""

    name: str
    kind: str
    agents: tuple[str, ...]
    total: float = 0.0
    C: np.ndarray | None = None
    d_min: float = 0.0
    weight: float = 0.0
    offsets: np.ndarray | None = None  # (len(agents), p)
    pairs: tuple[tuple[int, int], ...] = ()

    @property
    def is_constraint(self) -> bool:
        return self.kind in ("input_budget", "separation")


@dataclass(frozen=True, eq=False)
class Experiment:
    """A scenario file, resolved: global settings and one :class:`AgentSpec` per agent."""

    name: str
    source: str
    description: str
    dt: float
    steps: int
    seed: int
    Gamma: np.ndarray
    epsilon: float
    runtime: RuntimePolicy
    agents: tuple[AgentSpec, ...]
    verdict: VerdictPolicy = VerdictPolicy()
    couplings: tuple[Coupling, ...] = ()

    @property
    def has_links(self) -> bool:
        return any(a.links is not None for a in self.agents)

    def agent(self, agent_id: str) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(f"agent: expected one of {[a.id for a in self.agents]}, got {agent_id!r}")


def signals_of(a: AgentSpec) -> Signals:
    """The names and units of agent ``a`` (the defaults when it was built without them)."""
    if a.signals is not None:
        return a.signals
    return Signals.defaults(a.model.d, a.model.m, a.features.q)


def with_seed(exp: Experiment, seed: int) -> Experiment:
    """The same experiment with another seed (the link emulation draws from it)."""
    return replace(exp, seed=int(seed))
