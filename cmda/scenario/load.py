"""Loading a scenario: YAML (or a dict) -> schema -> :class:`Experiment`, once.

``load_experiment(path)`` validates the YAML, checks every matrix shape against the model
dimensions and the paper's hard requirements (``Gamma`` symmetric positive definite with
``lambda_max < 2``, ``epsilon > 0``, ``R`` positive definite, ...), and returns the resolved
:class:`cmda.scenario.experiment.Experiment`.

Every problem raises :class:`ScenarioError` whose message names the file and the YAML path,
e.g. ``wingrock.yaml: agents[1].W: expected 1x5, got 1x4``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from cmda.scenario.errors import ScenarioError
from cmda.scenario.experiment import Experiment
from cmda.scenario.resolve import resolve
from cmda.scenario.schema import ScenarioCfg
from netem.config import LinksConfig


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
            if part not in ("float", "int", "str", "bool", "none", "function-after", "function-before"):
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
    msg = e.get("msg", "invalid").removeprefix("Value error, ")
    if "expected" not in msg:
        msg = f"expected {msg[0].lower() + msg[1:]}, got {got!r}" if msg else f"invalid, got {got!r}"
    return ScenarioError(source, path, msg)


def parse_experiment(data: Any, source: str = "<scenario>") -> Experiment:
    """A scenario given as a parsed mapping (what ``yaml.safe_load`` returns)."""
    if not isinstance(data, dict):
        raise ScenarioError(source, "", f"expected a mapping at the top level, got {type(data).__name__}")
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
            raise ScenarioError(source, "links", str(err)) from None
    return resolve(cfg, source, links)


def read_scenario_data(path: str | Path) -> tuple[Any, str]:
    """The parsed YAML of a scenario file and its display name (for variants built from it)."""
    p = Path(path)
    source = p.name
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ScenarioError(source, "", f"expected a scenario file, got no file at {str(p)!r}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "", f"expected a readable YAML file, got {type(exc).__name__}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        raise ScenarioError(source, "", f"expected valid YAML, got a syntax error at {where}") from None
    return data, source


def load_experiment(path: str | Path) -> Experiment:
    """Read, validate and resolve a scenario file."""
    data, source = read_scenario_data(path)
    return parse_experiment(data, source)
