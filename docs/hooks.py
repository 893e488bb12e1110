"""MkDocs hook: the scenario schema page is generated from the pydantic models.

``docs/schema.md`` holds the marker ``<!-- scenario-schema -->``; this hook replaces it with one
table per model of :class:`cmda.scenario.schema.ScenarioCfg` (key, type, default, constraints),
read from the model's JSON schema, so the page cannot drift from what the loader accepts.
"""

from __future__ import annotations

import json
from typing import Any

MARKER = "<!-- scenario-schema -->"
_LIMITS = {"minimum": ">=", "maximum": "<=", "exclusiveMinimum": ">", "exclusiveMaximum": "<",
           "minItems": "items >=", "maxItems": "items <=", "minLength": "length >=", "maxLength": "length <="}


def _type(s: dict[str, Any]) -> str:
    if "$ref" in s:
        name = s["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{name.lower()})"
    if "const" in s:
        return f"`{json.dumps(s['const'])}`"
    if "enum" in s:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in s["enum"])
    for key in ("anyOf", "oneOf"):
        if key in s:
            return " \\| ".join(_type(x) for x in s[key])
    t = s.get("type")
    if t == "array":
        return f"list[{_type(s.get('items', {}))}]" if s.get("items") else "list"
    if t == "object":
        extra = s.get("additionalProperties")
        return f"mapping[str, {_type(extra)}]" if isinstance(extra, dict) and extra else "mapping"
    if t == "null":
        return "null"
    return str(t or "any")


def _limits(s: dict[str, Any]) -> str:
    parts = [f"{op} {s[k]}" for k, op in _LIMITS.items() if k in s]
    for key in ("anyOf", "oneOf"):
        for x in s.get(key, []):
            parts += [f"{op} {x[k]}" for k, op in _LIMITS.items() if k in x]
    return ", ".join(parts)


def _table(name: str, s: dict[str, Any]) -> str:
    lines = [f"### {name}", ""]
    if s.get("description"):
        lines += [" ".join(s["description"].split()), ""]
    req = set(s.get("required", []))
    lines += ["| key | type | default | constraints | notes |", "|---|---|---|---|---|"]
    for key, p in s.get("properties", {}).items():
        default = "*required*" if key in req else f"`{json.dumps(p.get('default'))}`" if "default" in p else ""
        note = " ".join(str(p.get("description", "")).split()).replace("|", "\\|")
        lines.append(f"| `{key}` | {_type(p)} | {default} | {_limits(p)} | {note} |")
    return "\n".join(lines)


def schema_markdown() -> str:
    from cmda.scenario.schema import ScenarioCfg
    from netem.config import LinksConfig

    out = []
    for title, model in (("The scenario file", ScenarioCfg), ("`links:` (the link emulation, netem)", LinksConfig)):
        js = model.model_json_schema()
        defs = js.pop("$defs", {})
        out.append(f"## {title}")
        out.append(_table(model.__name__, js))
        out += [_table(name, defs[name]) for name in sorted(defs)]
    return "\n\n".join(out) + "\n"


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:  # noqa: ARG001 - MkDocs hook
    if MARKER in markdown:
        return markdown.replace(MARKER, schema_markdown())
    return markdown
