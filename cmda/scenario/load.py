"""Loading a scenario: YAML (or a dict) -> schema -> :class:`Experiment`, once.

``load_experiment(path)`` validates the YAML, checks every matrix shape against the model
dimensions and the paper's hard requirements (``Gamma`` symmetric positive definite with
``lambda_max < 2``, ``epsilon > 0``, ``R`` positive definite, ...), and returns the resolved
:class:`cmda.scenario.experiment.Experiment`.

Every problem raises :class:`ScenarioError` whose message names the file and the YAML path,
e.g. ``wingrock.yaml: agents[1].W: expected 1x5, got 1x4``, and shows at most a short excerpt
of the offending value. The YAML is read within bounds (:mod:`cmda.scenario.yamlsafe`: file size,
nesting, alias expansion, duplicate keys); every number must be finite, and a boolean is never a
number (the schema is strict; ``links:`` has no boolean key at all).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from cmda.scenario import ids
from cmda.scenario.errors import ScenarioError, brief, clip
from cmda.scenario.experiment import Experiment
from cmda.scenario.generate import agent_ids
from cmda.scenario.resolve import resolve
from cmda.scenario.schema import AGENT_GENERATOR, AGENT_LIST, ScenarioCfg
from cmda.scenario.yamlsafe import MAX_FILE_BYTES, YamlLimit, load_yaml
from netem.config import LinksConfig

_KINDS = {bool: "a boolean", str: "a string", int: "an integer", float: "a number", list: "a list", dict: "a mapping",
          type(None): "nothing (null)"}


def _loc(loc: tuple[Any, ...], data: Any = None) -> str:
    """A YAML path from a pydantic ``loc``: keep the parts that index into the input data.

    Pydantic inserts union-member names (``float``, ``list[float]``) and discriminator tags
    (``linear``) that are not keys of the file; walking the input alongside drops exactly those.
    """
    out = ""
    node = data
    for part in loc:
        if isinstance(part, int) and isinstance(node, list) and 0 <= part < len(node):
            out += f"[{part}]"
            node = node[part]
        elif isinstance(part, str) and isinstance(node, dict) and part in node:
            out += ("." if out else "") + part
            node = node[part]
        elif isinstance(part, str) and isinstance(node, dict) and part in [v for v in node.values()
                                                                           if isinstance(v, str)]:
            continue  # a discriminated-union tag (the value of kind/mode/model), not a key
        elif data is None and isinstance(part, str):
            out += ("." if out else "") + part
        elif isinstance(part, str) and isinstance(node, dict) and not any(c in part for c in "[]()',"):
            # a key that is missing or unknown: still name it, it is where the problem is
            if part not in ("float", "int", "str", "bool", "none", "function-after", "function-before", AGENT_LIST,
                            AGENT_GENERATOR):
                out += ("." if out else "") + part
                node = None
    return out


def _pydantic_error(source: str, err: ValidationError, data: Any = None) -> ScenarioError:
    e = err.errors()[0]
    path = _loc(tuple(e.get("loc", ())), data)
    typ = e.get("type", "")
    got = e.get("input")
    if typ == "extra_forbidden":
        return ScenarioError(source, path, "unknown key (expected one of the documented keys, see docs/scenarios.md)")
    if typ == "missing":
        return ScenarioError(source, path, "expected this key, got nothing")
    kind = _KINDS.get(type(got), type(got).__name__)
    if typ in ("int_type", "float_type", "bool_type", "string_type", "list_type", "dict_type"):
        want = {"int_type": "an integer", "float_type": "a number", "bool_type": "a boolean (true/false)",
                "string_type": "a string", "list_type": "a list", "dict_type": "a mapping"}[typ]
        return ScenarioError(source, path, f"expected {want}, got {kind} {brief(got)}")
    if typ in ("finite_number",):
        return ScenarioError(source, path, f"expected a finite number, got {brief(got)}")
    if typ == "too_long":
        ctx = e.get("ctx", {})
        return ScenarioError(source, path, f"expected at most {ctx.get('max_length')} entries, got "
                                           f"{ctx.get('actual_length', 'more')}")
    msg = e.get("msg", "invalid").removeprefix("Value error, ")
    if "expected" not in msg:
        msg = f"expected {msg[0].lower() + msg[1:]}, got {brief(got)}" if msg else f"invalid, got {brief(got)}"
    return ScenarioError(source, path, msg)


def _values(data: Any, path: str = ""):
    """Every scalar of a parsed document with its YAML path (iterative: depth is bounded already)."""
    stack = [(path, data)]
    while stack:
        p, v = stack.pop()
        if isinstance(v, dict):
            stack.extend((f"{p}.{k}" if p else str(k), x) for k, x in v.items())
        elif isinstance(v, list):
            stack.extend((f"{p}[{i}]", x) for i, x in enumerate(v))
        else:
            yield p, v


def _precheck(data: dict[str, Any], source: str) -> None:
    """What the schema cannot say everywhere: no non-finite number anywhere, no boolean under ``links``."""
    for p, v in _values(data):
        if isinstance(v, float) and not math.isfinite(v):
            raise ScenarioError(source, p, f"expected a finite number, got {v!r}")
    if isinstance(data.get("links"), (dict, list)):
        for p, v in _values(data["links"], "links"):
            if isinstance(v, bool):
                raise ScenarioError(source, p, f"expected a number or a name, got a boolean ({v!r})")


def parse_experiment(data: Any, source: str = "<scenario>", agents: str | Sequence[str] | None = None) -> Experiment:
    """A scenario given as a parsed mapping (what ``yaml.safe_load`` returns).

    ``agents``: resolve only these agents (a selection such as ``"a1-a500,a7"``, checked against the
    scenario's ids: :class:`cmda.scenario.ids.SelectionError`, or a list of ids); the experiment then
    holds only them (with their indices in the scenario). A process that hosts some agents parses
    only what it needs: the others are neither drawn nor built."""
    if not isinstance(data, dict):
        raise ScenarioError(source, "", f"expected a mapping at the top level, got {type(data).__name__}")
    _precheck(data, source)
    try:
        cfg = ScenarioCfg.model_validate(data)
    except ValidationError as err:
        raise _pydantic_error(source, err, data) from None
    links = None
    if cfg.links is not None:
        try:
            links = LinksConfig.model_validate(cfg.links)
        except ValidationError as err:
            e = _pydantic_error(source, err, cfg.links)
            raise ScenarioError(source, "links." + e.path if e.path else "links", e.message) from None
        except ValueError as err:
            raise ScenarioError(source, "links", clip(str(err))) from None
    only = None
    if agents is not None:
        all_ids = agent_ids(cfg)
        only = ids.select(agents, all_ids) if isinstance(agents, str) else list(agents)
        unknown = [a for a in only if a not in set(all_ids)]
        if unknown:
            raise ids.SelectionError(f"expected agents of the scenario ({ids.describe(all_ids)}), got {unknown[0]!r}")
    return resolve(cfg, source, links, only)


def scenario_agent_ids(path: str | Path) -> list[str]:
    """Every agent id of a scenario file, in order, without resolving any agent (a coordinator shard picks its
    slice from them: cmda.harness.shards)."""
    data, source = read_scenario_data(path)
    try:
        return agent_ids(ScenarioCfg.model_validate(data))
    except ValidationError as err:
        raise _pydantic_error(source, err, data) from None


def read_scenario_data(path: str | Path) -> tuple[Any, str]:
    """The parsed YAML of a scenario file and its display name (for variants built from it)."""
    p = Path(path)
    source = p.name
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(source, "", f"expected a scenario file of at most {MAX_FILE_BYTES} bytes, got {size}")
        text = p.read_text()
    except FileNotFoundError:
        raise ScenarioError(source, "", f"expected a scenario file, got no file at {str(p)!r}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "", f"expected a readable YAML file, got {type(exc).__name__}") from None
    try:
        data = load_yaml(text)
    except YamlLimit as exc:
        raise ScenarioError(source, "", str(exc)) from None
    except RecursionError:
        raise ScenarioError(source, "", "expected a document of bounded depth, got one too deep to read") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise ScenarioError(source, "", f"expected valid YAML, got a syntax error at {where}") from None
    return data, source


def load_experiment(path: str | Path, agents: str | Sequence[str] | None = None,
                    count: int | None = None) -> Experiment:
    """Read, validate and resolve a scenario file (``agents``: only those, see :func:`parse_experiment`;
    ``count``: ``M`` of a generator, ``agents.count``)."""
    data, source = read_scenario_data(path)
    if count is not None:
        if not isinstance(data, dict) or not isinstance(data.get("agents"), dict):
            raise ScenarioError(source, "agents", f"expected generated agents (agents: {{count: M, ...}}) to set "
                                                  f"their count to {count}, got a list of agents")
        data = {**data, "agents": {**data["agents"], "count": int(count)}}
    return parse_experiment(data, source, agents)
