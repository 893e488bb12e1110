"""A secured run with hot-standby coordinators (issue #26): a router of its own, the coordinators its clients.

Without standbys the coordinator's session is the run's Zenoh router (:mod:`cmda.transport.security`). A
router that is one of the coordinators would take the whole run down with it (a frozen router freezes
every link), so a run with standbys has a router process of its own (``cmda coordinator --router-only``,
identity ``router``) and every coordinator is a client of it like the agents, each with its own identity:
``coordinator`` (the first active one) and ``coordinator-<k>`` for standby ``k`` (``cmda run --standby N``
makes those certificates in the run's CA). The ACL is the one of a run without standbys plus, for each
coordinator identity, what the router's own session used to do unchecked: put ``cmd/*``, ``tel/**`` and its
lease beats ``lease/*``, declare its token ``alive/coordinator/*``, receive ``obs/*``, the lease beats and
every token. An agent still receives only its own ``cmd/<id>``; nobody but a coordinator identity may put
``cmd/*`` or ``lease/*``. Pure: no zenoh, no cryptography.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from cmda.transport.security import (
    COORDINATOR,
    DEFAULT_LEASE_MS,
    NodeFiles,
    RunCerts,
    check_id,
    node_files,
    router_settings,
    zid_for_cert,
)

ROUTER = "router"


def standby_identity(k: int) -> str:
    """The certificate CN of standby ``k`` (1, 2, ...): ``coordinator-<k>``; 0 is the first active one."""
    if k < 0:
        raise ValueError(f"standby index: expected >= 0, got {k}")
    return COORDINATOR if k == 0 else f"{COORDINATOR}-{k}"


def identities(n_standby: int) -> list[str]:
    """The coordinator identities of a run with ``n_standby`` standbys, and the router's."""
    return [standby_identity(k) for k in range(n_standby + 1)] + [ROUTER]


def node(rc: RunCerts, identity: str) -> NodeFiles:
    """The files of ``identity`` in the run's certificate directory."""
    f = node_files(Path(rc.dir), check_id(identity, "identity"))
    if not f.cert.is_file():
        raise FileNotFoundError(f"--tls {rc.dir}: expected a certificate {f.cert} for {identity} (make it with "
                                f"`cmda certs {rc.dir} --agents ... --standby N`), got no such file")
    return f


def _k(run: str, *chunks: str) -> str:
    return "/".join(("cmda", run, *chunks))


def coordinator_grants(run: str, coordinators: Mapping[str, str]) -> dict[str, Any]:
    """ACL rules, subjects and policies for coordinator identities (CN -> zid) that are clients of the router."""
    rules, subjects, policies = [], [], []
    spec = [
        ("put", ["put"], "ingress", [_k(run, "cmd", "*"), _k(run, "cmdb", "*"), _k(run, "tel", "**"),
                                     _k(run, "lease", "*")]),
        ("rx", ["put"], "egress", [_k(run, "obs", "*"), _k(run, "obsb", "*"), _k(run, "lease", "*")]),
        ("sub", ["declare_subscriber"], "ingress", [_k(run, "obs", "*"), _k(run, "obsb", "*"), _k(run, "lease", "*")]),
        ("token", ["liveliness_token"], "ingress", [_k(run, "alive", COORDINATOR, "*")]),
        ("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [_k(run, "alive", "**")]),
        ("watch_rx", ["liveliness_token"], "egress", [_k(run, "alive", "**")]),
        ("decl_rx", ["declare_subscriber"], "egress", [_k(run, "**")]),
    ]
    for cn in sorted(coordinators):
        name = cn.replace("-", "_")
        sid = f"s_{name}"
        subjects.append({"id": sid, "cert_common_names": [cn], "zids": [coordinators[cn]]})
        ids = []
        for rname, msgs, flow, kes in spec:
            rid = f"{name}_{rname}"
            rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": list(msgs),
                          "key_exprs": list(kes)})
            ids.append(rid)
        policies.append({"id": f"p_{name}", "rules": ids, "subjects": [sid]})
    return {"rules": rules, "subjects": subjects, "policies": policies}


def router_only_settings(run: str, rc: RunCerts, router: NodeFiles, listen: Sequence[str], agents: Iterable[str],
                         n_standby: int, *, size_limits: Mapping[str, int] | None = None,
                         lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, Any]:
    """The router of a run with ``n_standby`` standbys: :func:`router_settings` with the ``router`` identity
    (``router``: its files, the key in memory when read from ``--key-fd``) and the coordinators as ACL subjects
    of their own."""
    d = router_settings(run, replace(rc, coordinator=router), listen, agents, size_limits=size_limits,
                        lease_ms=lease_ms)
    coords = {cn: zid_for_cert(node(rc, cn).cert) for cn in identities(n_standby)[:-1]}
    extra = coordinator_grants(run, coords)
    acl = d["access_control"]
    for k in ("rules", "subjects", "policies"):
        acl[k] = [*acl[k], *extra[k]]
    return d
