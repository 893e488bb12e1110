"""A secured run's Zenoh configuration: the coordinator is a mutual-TLS router with an access-control list,
agents and observers are TLS clients (docs/security.md). Pure: no zenoh, no cryptography.

* **Identity = certificate CN and Zenoh session id.** A node's CN is its identity (``coordinator``,
  ``agent-<id>``, ``observer-<name>``; Zenoh reports it as the link's ``auth_identifier`` and the ACL
  matches it as ``cert_common_names``), and its session id is :func:`zid_for_cert` of its certificate.
  Every ACL subject names both, so one identity is one session: a second session with the same
  certificate and session id is refused by Zenoh while the first is connected, and with another
  session id it matches no subject and can neither send nor receive anything (default deny).
  Zenoh has no call to close a remote session, so *refuse* is the policy (not *replace*).
* **The ACL** (:func:`build_acl`, default deny) lets each agent put only its own ``obs/<id>``, ``tel/*/<id>``
  keys and token, receive only ``cmd/<id>`` and the coordinator's tokens; a host (``host-<name>``) the same
  for exactly the agents its certificate names; observers only subscribe and declare ``alive/dashboard/*``.
  The coordinator's own session is the router: what it publishes (``cmd/*``, ``tel/design/*``, its
  token) is never ACL-checked on the way in, only filtered on the way out to each remote, and no
  remote identity may publish those keys.
* **Settings** (:func:`router_settings`, :func:`client_settings`) are flat ``{config path: JSON value}``
  dicts that :class:`cmda.transport.zenoh.ZenohTransport` applies with ``insert_json5`` (an unknown
  key raises, so a typo cannot silently weaken the configuration): ``tls/`` only, mTLS, names verified,
  multicast and gossip scouting off, shared memory off (with it on, a same-host sender's large payload
  bypasses ``max_message_size``), a 1 MiB message bound and per-key payload bounds from the scenario.

:func:`on_link` classifies the sessions the router sees (``bound``, ``impostor``, ``unknown``) for the
coordinator's log. Certificates are made by :mod:`cmda.transport.certs`; this module knows their layout.
A coordinator shard's rules are in :mod:`cmda.transport.shard_acl`.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# who is connected (the router's sessions against the expected identities): re-exported from here
from cmda.transport.sessions import (  # noqa: F401
    BOUND,
    IMPOSTOR,
    UNKNOWN,
    SessionEvent,
    Sessions,
    bound_identities,
    classify,
    on_link,
)

ROOT = "cmda"
COORDINATOR = "coordinator"          # the coordinator's identity (certificate CN)
AGENT_PREFIX = "agent-"
HOST_PREFIX = "host-"                # one session speaking for many agents (cmda agent --id a1-a500)
OBSERVER_PREFIX = "observer-"
SHARD_PREFIX = "coordinator-s"       # shard k >= 2 of a sharded fleet (cmda.harness.shards): coordinator-s<k>
DEFAULT_LEASE_MS = 2000
MAX_MESSAGE_BYTES = 1 << 20          # largest Zenoh message any secured node accepts (Zenoh's default: 1 GiB)
DEFAULT_PORT = 7447
_ID = re.compile(r"[A-Za-z0-9_\-]{1,64}")



def check_id(part: str, what: str) -> str:
    if not isinstance(part, str) or not _ID.fullmatch(part):
        raise ValueError(f"{what}: expected 1-64 characters of [A-Za-z0-9_-], got {part!r}")
    return part


def agent_identity(agent_id: str) -> str:
    """The certificate CN of agent ``agent_id`` (``a1`` -> ``agent-a1``)."""
    if agent_id == COORDINATOR:
        raise ValueError("agent id: 'coordinator' is the coordinator's")
    return AGENT_PREFIX + check_id(agent_id, "agent id")


def host_identity(name: str) -> str:
    """The certificate CN of agent host ``name`` (``h1`` -> ``host-h1``): one session speaking for the agents
    its certificate names (:func:`cmda.transport.certs.host_agents`)."""
    return HOST_PREFIX + check_id(name, "host name")


def observer_identity(name: str) -> str:
    """The certificate CN of observer ``name`` (``dashboard`` -> ``observer-dashboard``)."""
    return OBSERVER_PREFIX + check_id(name, "observer name")


# --------------------------------------------------------------------------- the certificate directory


@dataclass(frozen=True)
class NodeFiles:
    identity: str   # the CN
    cert: Path      # <dir>/<identity>.pem
    key: Path       # <dir>/<identity>.key (mode 0600)
    key_pem: bytes | None = None  # the private key in memory (read from --key-fd; then there is no key file)


@dataclass(frozen=True)
class RunCerts:
    """A certificate directory (``cmda certs DIR``): ``ca.pem`` and one ``<identity>.pem/.key`` per node."""

    dir: Path
    ca: Path
    coordinator: NodeFiles
    agents: Mapping[str, NodeFiles]      # agent id -> files
    observers: Mapping[str, NodeFiles]   # observer name -> files
    hosts: Mapping[str, NodeFiles] = field(default_factory=dict)            # host name -> files
    host_agents: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # host name -> the agents it hosts
    # (read from each host certificate by cmda.transport.certs.host_agents: signed by the run's CA)
    shards: Mapping[int, NodeFiles] = field(default_factory=dict)               # shard k >= 2 -> files
    shard_agents: Mapping[int, tuple[str, ...]] = field(default_factory=dict)   # shard k -> the agents it serves
    # (the same extension as a host's: cmda.transport.certs.with_host_agents reads both)


def node_files(dir: Path, identity: str) -> NodeFiles:
    return NodeFiles(identity, dir / f"{identity}.pem", dir / f"{identity}.key")


def load_run_certs(dir: str | os.PathLike[str]) -> RunCerts:
    """Find the files :func:`cmda.transport.certs.write_run_certs` wrote (what ``--tls DIR`` reads)."""
    d = Path(dir)
    ca = d / "ca.pem"
    if not ca.is_file():
        raise FileNotFoundError(f"--tls {d}: expected a CA certificate {ca} (make the directory with "
                                f"`cmda certs {d} --agents ...`), got no such file")
    agents = {p.stem[len(AGENT_PREFIX):]: node_files(d, p.stem) for p in sorted(d.glob(f"{AGENT_PREFIX}*.pem"))}
    observers = {p.stem[len(OBSERVER_PREFIX):]: node_files(d, p.stem)
                 for p in sorted(d.glob(f"{OBSERVER_PREFIX}*.pem"))}
    hosts = {p.stem[len(HOST_PREFIX):]: node_files(d, p.stem) for p in sorted(d.glob(f"{HOST_PREFIX}*.pem"))}
    shards = {int(p.stem[len(SHARD_PREFIX):]): node_files(d, p.stem) for p in sorted(d.glob(f"{SHARD_PREFIX}*.pem"))
              if p.stem[len(SHARD_PREFIX):].isdigit()}
    return RunCerts(d, ca, node_files(d, COORDINATOR), agents, observers, hosts, shards=shards)


def _key_settings(node: NodeFiles, role: str) -> dict[str, Any]:
    """Zenoh's setting of a node's private key: inline (``*_base64``) when it is in memory, else its file
    (refused if others may read it)."""
    if node.key_pem is not None:
        return {f"transport/link/tls/{role}_private_key_base64": base64.b64encode(node.key_pem).decode()}
    check_private_key(node.key)
    return {f"transport/link/tls/{role}_private_key": str(node.key)}


def check_private_key(path: Path) -> None:
    """Refuse a missing private key, or one that group or others may read (as ssh does)."""
    try:
        mode = os.stat(path).st_mode & 0o777
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: expected this node's private key, got no such file") from None
    if mode & 0o077:
        raise PermissionError(f"{path}: expected a private key of mode 0600, got {mode:o} (chmod 600 {path})")


def _der(cert_path: Path) -> bytes:
    text = Path(cert_path).read_text()
    m = re.search(r"-----BEGIN CERTIFICATE-----(.+?)-----END CERTIFICATE-----", text, re.S)
    if m is None:
        raise ValueError(f"{cert_path}: expected a PEM certificate, got none")
    return base64.b64decode("".join(m.group(1).split()))


def zid_for_cert(cert_path: str | os.PathLike[str]) -> str:
    """The Zenoh session id a node uses with this certificate: 32 hex digits of SHA-256 of its DER.

    Not a secret: the router (which reads every node's certificate) and the node compute the same
    value, and the ACL subjects name it next to the CN, so that one identity is one session. The first
    digit is never 0 (Zenoh refuses a leading zero in ``id``).
    """
    h = hashlib.sha256(_der(Path(cert_path))).hexdigest()[:32]
    return ("1" + h[1:]) if h[0] == "0" else h


# --------------------------------------------------------------------------- the ACL


@dataclass(frozen=True)
class Identities:
    """Identity (CN) and session id of every node a router admits."""

    coordinator: tuple[str, str]                                  # (cn, zid)
    agents: Mapping[str, tuple[str, str]]                         # agent id -> (cn, zid): its own session
    observers: Mapping[str, tuple[str, str]] = field(default_factory=dict)
    hosts: Mapping[str, tuple[str, str, tuple[str, ...]]] = field(default_factory=dict)  # name -> (cn, zid, agents)
    shards: Mapping[int, tuple[str, str, tuple[str, ...]]] = field(default_factory=dict)  # k -> (cn, zid, agents)

    def expected(self) -> dict[str, str]:
        """CN -> zid of every identity (for :class:`Sessions`)."""
        return dict((self.coordinator, *self.agents.values(), *self.observers.values(),
                     *((cn, zid) for cn, zid, _ in self.hosts.values()),
                     *((cn, zid) for cn, zid, _ in self.shards.values())))


def identities_from_certs(rc: RunCerts, agents: Iterable[str]) -> Identities:
    """The identities of ``agents`` and of every observer in ``rc``: each agent is spoken for by exactly one
    session, its own (``agent-<id>.pem``) or the host whose certificate names it (``host-<name>.pem``); an
    agent covered by none, or by two, is refused. Hosts that cover none of ``agents`` are left out."""
    agents = list(agents)
    owner: dict[str, str] = {}
    for h in sorted(rc.host_agents):
        for a in rc.host_agents[h]:
            if a in owner:
                raise ValueError(f"--tls {rc.dir}: expected each agent in one host certificate, got {a!r} in "
                                 f"host-{owner[a]} and host-{h}")
            owner[a] = h
    for a in (a for a in agents if a in owner and a in rc.agents):
        raise ValueError(f"--tls {rc.dir}: expected one identity per agent, got {a!r} with a certificate of its "
                         f"own and in host-{owner[a]}'s (remove one)")
    missing = [a for a in agents if a not in rc.agents and a not in owner]
    if missing:
        raise FileNotFoundError(f"--tls {rc.dir}: expected a certificate for every agent (its own or a host's), got "
                                f"none for {missing[:8]} (make them with `cmda certs {rc.dir} --agents ...`)")
    mine = set(agents)
    served = {h: tuple(a for a in ids if a in mine) for h, ids in sorted(rc.host_agents.items()) if h in rc.hosts}
    hosts = {h: (host_identity(h), zid_for_cert(rc.hosts[h].cert), ids) for h, ids in served.items() if ids}
    shards = {k: (f"{SHARD_PREFIX}{k}", zid_for_cert(f.cert), tuple(a for a in rc.shard_agents.get(k, ()) if a in mine))
              for k, f in sorted(rc.shards.items())}
    return Identities((COORDINATOR, zid_for_cert(rc.coordinator.cert)),
                      {a: (agent_identity(a), zid_for_cert(rc.agents[a].cert)) for a in agents if a not in owner},
                      {o: (observer_identity(o), zid_for_cert(f.cert)) for o, f in rc.observers.items()}, hosts,
                      shards)


def _k(run: str, *chunks: str) -> str:
    return "/".join((ROOT, run, *chunks))


def _rule(rid: str, messages: Sequence[str], flow: str, key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(key_exprs)}


def build_acl(run: str, ids: Identities) -> dict[str, Any]:
    """The ``access_control`` section of the router (the coordinator's session) of run ``run``.

    Zenoh applies it per remote session: *ingress* is what that session sends to the router, *egress*
    what the router forwards to it; a rule matches when its key expression includes the message's
    (a subscription on ``tel/**`` needs a rule on ``tel/**``). Pitfalls (docs/security.md): a declared
    publisher sends only to subscribers it has been told of, so each agent needs the egress
    ``declare_subscriber`` rule on ``cmda/<run>/**`` or nothing it publishes flows, silently; the
    router's own session (the coordinator) is never checked on ingress, so it gets no rules.
    """
    check_id(run, "run id")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def grant(name: str, cn: str, zid: str, spec: Sequence[tuple[str, Sequence[str], str, Sequence[str]]]) -> None:
        sid = f"s_{name}"
        subjects.append({"id": sid, "cert_common_names": [cn], "zids": [zid]})
        ids_ = []
        for rname, msgs, flow, kes in spec:
            rules.append(_rule(f"{name}_{rname}", msgs, flow, kes))
            ids_.append(f"{name}_{rname}")
        policies.append({"id": f"p_{name}", "rules": ids_, "subjects": [sid]})

    coordinator_token = _k(run, "alive", COORDINATOR, "*")

    Spec = list[tuple[str, Sequence[str], str, Sequence[str]]]

    def speaks_for(agents: Sequence[str], host: str | None = None) -> Spec:
        # an agent, or a host of several (which also has its batches: obsb/<host> out, cmdb/<host> in)
        batch_out, batch_in = ([_k(run, "obsb", host)], [_k(run, "cmdb", host)]) if host else ([], [])
        return [
            ("put", ["put"], "ingress", [k for a in agents for k in (
                _k(run, "obs", a), _k(run, "tel", "agent", a), _k(run, "tel", "agent_info", a),
                _k(run, "tel", "event", a), _k(run, "tel", "link", f"{a}-up"), _k(run, "tel", "status", a))]
             + batch_out),
            ("sub", ["declare_subscriber"], "ingress", [_k(run, "cmd", a) for a in agents] + batch_in),
            ("rx", ["put"], "egress", [_k(run, "cmd", a) for a in agents] + batch_in),
            ("token", ["liveliness_token"], "ingress", [_k(run, "alive", "agent", a) for a in agents]),
            ("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [coordinator_token]),
            ("watch_rx", ["liveliness_token"], "egress", [coordinator_token]),
            ("decl_rx", ["declare_subscriber"], "egress", [_k(run, "**")]),
        ]

    for a in sorted(ids.agents):
        cn, zid = ids.agents[a]
        grant(f"agent_{a}", cn, zid, speaks_for([a]))
    for h in sorted(ids.hosts):
        cn, zid, hosted = ids.hosts[h]
        grant(f"host_{h}", cn, zid, speaks_for(hosted, h))
    for k in sorted(ids.shards):  # a coordinator shard (cmda.harness.shards): a client serving exactly its agents
        from cmda.transport.shard_acl import shard_rules

        cn, zid, served = ids.shards[k]  # its hosts: those whose agents it serves (hosts never straddle shards)
        mine = [h for h, v in ids.hosts.items() if set(v[2]) <= set(served)]
        grant(f"shard_{k}", cn, zid, shard_rules(run, served, mine))
    for o in sorted(ids.observers):
        cn, zid = ids.observers[o]
        grant(f"observer_{o}", cn, zid, [
            ("sub", ["declare_subscriber"], "ingress", [_k(run, "tel", "**")]),
            ("rx", ["put"], "egress", [_k(run, "tel", "**")]),
            ("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [_k(run, "alive", "**")]),
            ("watch_rx", ["liveliness_token"], "egress", [_k(run, "alive", "**")]),
            # the dashboard announces itself once subscribed (the launcher waits for it; docs/dashboard.md)
            ("token", ["liveliness_token"], "ingress", [_k(run, "alive", "dashboard", "*")]),
        ])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- settings


def _base(mode: str, lease_ms: int) -> dict[str, Any]:
    return {"mode": mode,
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": False,
            "adminspace/enabled": False,
            "transport/link/tx/lease": lease_ms,
            "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
            "transport/shared_memory/enabled": False,
            "transport/link/protocols": ["tls"],
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/verify_name_on_connect": True,
            "transport/link/tls/close_link_on_expiration": True}


def _tls_only(endpoints: Sequence[str], what: str) -> list[str]:
    bad = [e for e in endpoints if not e.startswith("tls/")]
    if bad or not endpoints:
        raise ValueError(f"{what}: expected tls/HOST:PORT endpoints with --tls, got {list(endpoints) or 'none'}")
    return list(endpoints)


def router_settings(run: str, rc: RunCerts, listen: Sequence[str], agents: Iterable[str], *,
                    size_limits: Mapping[str, int] | None = None, lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, Any]:
    """The coordinator's session: a Zenoh router, ``tls/`` only with mutual TLS, the run's ACL.

    ``size_limits``: payload bounds for what remote sessions put, by key expression relative to
    ``cmda/<run>/`` (``{"obs/*": 512, "tel/**": 65536}``; inclusive).
    """
    keys = {**_key_settings(rc.coordinator, "listen"), **_key_settings(rc.coordinator, "connect")}
    ids = identities_from_certs(rc, list(agents))
    d = _base("router", lease_ms)
    d.update({"id": ids.coordinator[1],
              "listen/endpoints": _tls_only(listen, "--listen"),
              "connect/endpoints": [],
              "transport/unicast/max_links": 1,  # a second session with a connected zid is refused, not added
              "transport/link/tls/root_ca_certificate": str(rc.ca),
              "transport/link/tls/listen_certificate": str(rc.coordinator.cert),
              "transport/link/tls/connect_certificate": str(rc.coordinator.cert),
              **keys,
              "access_control": build_acl(run, ids)})
    if size_limits:
        d["low_pass_filter"] = [{"id": f"size_{i}", "flows": ["ingress"], "messages": ["put"],
                                 "key_exprs": [_k(run, ke)], "size_limit": int(n)}
                                for i, (ke, n) in enumerate(sorted(size_limits.items()))]
    return d


def client_settings(ca: Path, node: NodeFiles, connect: Sequence[str], *, open_timeout_s: float = 0.0,
                    lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, Any]:
    """An agent's or observer's session: a client of the coordinator's router over mutual TLS.

    ``open_timeout_s``: how long opening waits for the router (retrying); 0: fail at once.
    """
    key = _key_settings(node, "connect")
    d = _base("client", lease_ms)
    d.update({"id": zid_for_cert(node.cert),
              "connect/endpoints": _tls_only(connect, "--connect"),
              "connect/timeout_ms": int(open_timeout_s * 1000),
              # a restarted coordinator (router) is found again within 0.5 s (Zenoh's default backoff is 1, 2, 4 s)
              "connect/retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
              "listen/endpoints": [],
              "transport/link/tls/root_ca_certificate": str(ca),
              "transport/link/tls/connect_certificate": str(node.cert),
              **key})
    return d
