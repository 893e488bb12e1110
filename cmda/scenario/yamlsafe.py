"""Reading a scenario's YAML with bounds: file size, nesting depth, alias expansion, duplicate keys.

PyYAML's ``safe_load`` builds aliases as shared references, so a few hundred bytes (an "alias
bomb") describe a structure with billions of nodes that hangs whatever walks it; its composer is
recursive, so a few thousand nested brackets raise ``RecursionError``; and a repeated key silently
replaces the first. Before anything is built, :func:`load_yaml`

1. refuses files larger than :data:`MAX_FILE_BYTES`;
2. walks the *event* stream (an iterative parser) counting nesting depth and the size every node
   would have with its aliases expanded (linear time, whatever the aliases do); refuses more than
   :data:`MAX_DEPTH` levels or :data:`MAX_NODES` expanded nodes;
3. composes with a loader that rejects duplicate keys and reads ``1e-3`` as a number (YAML 1.2;
   YAML 1.1 makes it a string).

Every problem is a :class:`YamlLimit` whose message names where it is (line and column), never
the value.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

MAX_FILE_BYTES = 1 << 20   # 1 MiB: the largest scenario in the repository is ~3 KiB
MAX_DEPTH = 32             # the deepest scenario key is 6 levels down
MAX_NODES = 200_000        # expanded (aliases counted as copies)


class YamlLimit(ValueError):
    """A YAML document cmda refuses (too large, too deep, duplicate key, ...)."""


_FLOAT_12 = re.compile(r"^[-+]?(?:[0-9][0-9_]*)?(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")


class _Loader(yaml.SafeLoader):
    """Safe loader: duplicate keys are errors, ``1e-3``/``5E+2`` are floats."""


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            dup = key in seen
        except TypeError:  # an unhashable key (a list as a key): PyYAML refuses it below
            dup = False
        if dup:
            m = key_node.start_mark
            raise YamlLimit(f"expected unique keys, got a second {_brief(key)} at line {m.line + 1}, "
                            f"column {m.column + 1}")
        seen[key] = True
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _brief(v: Any, limit: int = 40) -> str:
    r = repr(v)
    return r if len(r) <= limit else r[:limit] + "..."


def _where(ev: yaml.Event) -> str:
    m = ev.start_mark
    return f"line {m.line + 1}, column {m.column + 1}" if m is not None else "?"


def check_events(text: str) -> None:
    """Depth and expanded size from the event stream (raises :class:`YamlLimit`)."""
    sizes: dict[str, int] = {}   # anchor -> expanded size of its node
    stack: list[list[Any]] = []  # open collections: [size so far, anchor]
    open_anchors: set[str] = set()
    total = 0

    def add(n: int, ev: yaml.Event) -> None:
        nonlocal total
        total += n
        if total > MAX_NODES:
            raise YamlLimit(f"expected at most {MAX_NODES} nodes with aliases expanded, got more "
                            f"(alias expansion, at {_where(ev)})")
        if stack:
            stack[-1][0] += n

    for ev in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(ev, yaml.CollectionStartEvent):
            if len(stack) >= MAX_DEPTH:
                raise YamlLimit(f"expected at most {MAX_DEPTH} levels of nesting, got more (at {_where(ev)})")
            stack.append([1, ev.anchor])
            if ev.anchor is not None:
                open_anchors.add(ev.anchor)
        elif isinstance(ev, yaml.CollectionEndEvent):
            size, anchor = stack.pop()
            if anchor is not None:
                sizes[anchor] = size
                open_anchors.discard(anchor)
            if stack:
                stack[-1][0] += size
            else:
                total = max(total, size)
        elif isinstance(ev, yaml.ScalarEvent):
            if ev.anchor is not None:
                sizes[ev.anchor] = 1
            add(1, ev)
        elif isinstance(ev, yaml.AliasEvent):
            if ev.anchor in open_anchors:
                raise YamlLimit(f"expected no recursive alias, got *{ev.anchor} inside &{ev.anchor} (at {_where(ev)})")
            add(sizes.get(ev.anchor, 1), ev)
        if stack and stack[0][0] > MAX_NODES:
            raise YamlLimit(f"expected at most {MAX_NODES} nodes with aliases expanded, got more "
                            f"(alias expansion, at {_where(ev)})")


def load_yaml(text: str) -> Any:
    """The parsed document, within the limits above (raises :class:`YamlLimit` or :class:`yaml.YAMLError`)."""
    n = len(text.encode("utf-8", errors="replace"))
    if n > MAX_FILE_BYTES:
        raise YamlLimit(f"expected a scenario file of at most {MAX_FILE_BYTES} bytes, got {n}")
    check_events(text)
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
