"""``cmda.Experiment``: a scenario in code, validated exactly as a YAML file is.

An :class:`Experiment` holds the scenario's data (the mapping a YAML file parses to) and the
resolved, frozen :class:`cmda.scenario.experiment.Experiment` built from it by the same loader
as ``cmda run`` (:func:`cmda.scenario.load.parse_experiment`). Every change (``with_seed``,
``with_agents``, ``replace``) builds new data and validates it again, so a mistake raises the same
:class:`cmda.scenario.errors.ScenarioError` as the same mistake in a file.
"""

from __future__ import annotations

import copy
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cmda.scenario.errors import ScenarioError
from cmda.scenario.experiment import Experiment as Resolved
from cmda.scenario.load import parse_experiment, read_scenario_data

__all__ = ["Experiment", "ScenarioError", "load", "merge"]


def merge(base: Any, changes: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of ``base`` with ``changes`` merged in: mappings merge key by key, anything else
    (numbers, lists, ``None``) replaces the value."""
    out = copy.deepcopy(dict(base)) if isinstance(base, Mapping) else {}
    for k, v in changes.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


class Experiment:
    """A validated scenario: its data (``.data``, what the YAML file says) and the resolved
    experiment the runtime uses (``.resolved``).

    Build one with :func:`cmda.load` (a YAML file) or ``Experiment(mapping)`` (a dict with the
    keys of a scenario file, docs/scenarios.md). It is immutable: the ``with_*`` methods and
    :meth:`replace` return a new, validated experiment.
    """

    __slots__ = ("_data", "_resolved", "_path")

    def __init__(self, data: Mapping[str, Any], *, source: str = "<scenario>", path: str | Path | None = None):
        if not isinstance(data, Mapping):
            raise ScenarioError(source, "", f"expected a mapping at the top level, got {type(data).__name__}")
        self._data: dict[str, Any] = copy.deepcopy(dict(data))
        self._resolved: Resolved = parse_experiment(copy.deepcopy(self._data), source)
        self._path = Path(path) if path is not None else None

    # ---------------------------------------------------------------- construction

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<scenario>") -> Experiment:
        """The experiment of a scenario given as a mapping (``source`` names it in errors)."""
        return cls(data, source=source)

    @classmethod
    def from_yaml(cls, path: str | Path) -> Experiment:
        """The experiment of a scenario file (the same as :func:`cmda.load`)."""
        data, source = read_scenario_data(path)
        if not isinstance(data, Mapping):
            raise ScenarioError(source, "", f"expected a mapping at the top level, got {type(data).__name__}")
        return cls(data, source=source, path=path)

    def _derive(self, data: dict[str, Any]) -> Experiment:
        return Experiment(data, source=self.source)

    def replace(self, **changes: Any) -> Experiment:
        """A new experiment with top-level keys changed, merged deeply into the data.

        ``exp.replace(steps=100, adaptation={"Gamma": 3.0})`` keeps ``adaptation.epsilon``;
        lists (``agents``) and scalars are replaced as a whole.
        """
        return self._derive(merge(self._data, changes))

    def with_seed(self, seed: int) -> Experiment:
        """The same experiment with another seed (the link emulation draws from it)."""
        return self._derive(merge(self._data, {"seed": int(seed)}))

    def with_steps(self, steps: int) -> Experiment:
        """The same experiment with another default number of steps."""
        return self._derive(merge(self._data, {"steps": int(steps)}))

    def with_agents(self, agents: Sequence[Mapping[str, Any]] | None = None, /,
                    **by_id: Mapping[str, Any]) -> Experiment:
        """Replace the agent list, or change agents by id (merged deeply into each agent's entry).

        ``exp.with_agents(a1={"x0": [-5.0, 3.0]})`` changes one agent's initial state;
        ``exp.with_agents([{...}, {...}])`` gives the full list; both may be combined (the list first).
        """
        data = copy.deepcopy(self._data)
        if agents is not None:
            data["agents"] = [copy.deepcopy(dict(a)) for a in agents]
        entries = data.get("agents")
        if by_id:
            ids = [a.get("id") for a in entries] if isinstance(entries, list) else []
            for aid, change in by_id.items():
                if aid not in ids:
                    raise ScenarioError(self.source, "agents", f"expected an agent id in {ids}, got {aid!r}")
                i = ids.index(aid)
                entries[i] = merge(entries[i], change)
        return self._derive(data)

    # ---------------------------------------------------------------- views

    @property
    def data(self) -> dict[str, Any]:
        """A copy of the scenario's data (the mapping of its YAML file)."""
        return copy.deepcopy(self._data)

    @property
    def resolved(self) -> Resolved:
        """The resolved, frozen experiment (read-only arrays) that the runtime uses."""
        return self._resolved

    @property
    def path(self) -> Path | None:
        """The file it was loaded from, if it was loaded and not changed since."""
        return self._path

    @property
    def name(self) -> str:
        return self._resolved.name

    @property
    def source(self) -> str:
        return self._resolved.source

    @property
    def seed(self) -> int:
        return self._resolved.seed

    @property
    def steps(self) -> int:
        return self._resolved.steps

    @property
    def dt(self) -> float:
        return self._resolved.dt

    @property
    def agent_ids(self) -> list[str]:
        return [a.id for a in self._resolved.agents]

    def to_yaml(self) -> str:
        """The scenario's data as YAML (loading it gives an equal experiment)."""
        import yaml

        return yaml.safe_dump(self._data, sort_keys=False)

    def __eq__(self, other: object) -> bool:
        """Equal when the resolved experiments are equal field by field (arrays by value; the file
        name a scenario came from is not compared). ``Q: 0.5`` and ``Q: [[0.5]]`` are equal."""
        if not isinstance(other, Experiment):
            return NotImplemented
        return same(self._resolved, other._resolved)

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return (f"Experiment(name={self.name!r}, source={self.source!r}, agents={self.agent_ids}, dt={self.dt:g}, "
                f"steps={self.steps}, seed={self.seed})")


def load(path: str | Path) -> Experiment:
    """Read, validate and resolve a scenario file (errors: :class:`ScenarioError`, naming the file and key)."""
    return Experiment.from_yaml(path)


def same(a: Any, b: Any, _skip: frozenset[str] = frozenset({"source"})) -> bool:
    """Structural equality of resolved objects: dataclasses field by field, arrays by value, CasADi
    functions by their serialized form."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b, equal_nan=True))
    if is_dataclass(a) and not isinstance(a, type):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a)
                   if f.name not in _skip and f.compare)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if type(a).__module__.startswith("casadi"):
        return a.serialize() == b.serialize()
    return bool(a == b)
