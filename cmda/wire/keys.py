"""Every Zenoh key expression cmda uses, in one place (docs/protocol.md)."""

from __future__ import annotations

import re

ROOT = "cmda"
COORDINATOR = "coordinator"  # the coordinator's node id and role (an agent may not take this id)
_CHUNK = re.compile(r"[A-Za-z0-9_\-]{1,64}")
_INCARNATION = re.compile(r"[0-9a-f]{16}")  # a coordinator's incarnation id: 64 random bits, lowercase hex


def is_id(text: object) -> bool:
    """A well-formed run id, node id or key chunk (1-64 characters of ``[A-Za-z0-9_-]``)."""
    return isinstance(text, str) and _CHUNK.fullmatch(text) is not None


def is_incarnation(text: object) -> bool:
    """A well-formed coordinator incarnation id (16 lowercase hex digits)."""
    return isinstance(text, str) and _INCARNATION.fullmatch(text) is not None


def _check(part: str, what: str) -> str:
    if not _CHUNK.fullmatch(part):
        raise ValueError(f"{what}: expected 1-64 characters of [A-Za-z0-9_-], got {part!r}")
    return part


def obs(run: str, agent: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/obs/{_check(agent, 'agent id')}"


def cmd(run: str, agent: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/cmd/{_check(agent, 'agent id')}"


def obs_batch(run: str, host: str) -> str:
    """A host's observation batches (``runtime.host_messages``): ``cmda/<run>/obsb/<host>``."""
    return f"{ROOT}/{_check(run, 'run id')}/obsb/{_check(host, 'host name')}"


def cmd_batch(run: str, host: str) -> str:
    """The coordinator's command batches to a host: ``cmda/<run>/cmdb/<host>``."""
    return f"{ROOT}/{_check(run, 'run id')}/cmdb/{_check(host, 'host name')}"


def all_obs_batches(run: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/obsb/*"


def telemetry(run: str, kind: str, sender: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/tel/{kind}/{_check(sender, 'sender')}"


def alive(run: str, role: str, node: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/alive/{role}/{_check(node, 'node id')}"


def coordinator_token(run: str, incarnation: str) -> str:
    """The liveliness token of one coordinator incarnation: ``cmda/<run>/alive/coordinator/<incarnation>``."""
    if not is_incarnation(incarnation):
        raise ValueError(f"incarnation: expected 16 lowercase hex digits, got {incarnation!r}")
    return alive(run, COORDINATOR, incarnation)


def incarnation_of(token_key: str) -> str | None:
    """The incarnation id a coordinator token key names (None: its last chunk is not one)."""
    last = last_chunk(token_key)
    return last if is_incarnation(last) else None


def all_obs(run: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/obs/*"


def telemetry_of_kind(run: str, kind: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/tel/{_check(kind, 'telemetry kind')}/*"


def all_telemetry(run: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/tel/**"


def all_alive(run: str, role: str = "*") -> str:
    return f"{ROOT}/{_check(run, 'run id')}/alive/{role}/*"


def whole_run(run: str) -> str:
    return f"{ROOT}/{_check(run, 'run id')}/**"


def last_chunk(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for ``*`` (one chunk) and ``**`` (any chunks)."""
    p, k = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or p[i] == k[j]) and rec(i + 1, j + 1)

    return rec(0, 0)
