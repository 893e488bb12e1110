"""A run's certificate authority and one X.509 v3 certificate per node, for Zenoh mutual TLS.

The directory :func:`write_run_certs` makes (mode 0700; the layout :mod:`cmda.transport.security` reads)::

    ca.pem                       the CA certificate (public: every node needs it)
    coordinator.pem / .key       the coordinator (the Zenoh router): server and client authentication
    agent-<id>.pem / .key        one per agent that runs in a process of its own
    host-<name>.pem / .key       one per agent host (one process, one session, many agents): the agents it
                                 speaks for are in the certificate (HOSTED_AGENTS, signed by the CA), and the
                                 coordinator's access-control list gives it exactly their keys
    observer-<name>.pem / .key   one per observer (the dashboard, the launcher's progress watcher, ...)
    coordinator-s<k>.pem / .key  shard k >= 2 of a sharded fleet (cmda.harness.shards): its agents in the
                                 same extension as a host's; the ACL lets it command only them
    ca.key                       only with ``keep_ca_key``: by default the CA's private key is never
                                 written, so nobody can add a certificate to the run afterwards

The CN is the node's identity. What rustls (Zenoh 1.10.2) needs, each tested
(tests/unit/cmda/transport/test_certs.py, tests/integration/test_security.py): **v3** certificates (a
v1 leaf, as ``openssl x509 -req`` without extensions makes, stops even the router:
``UnsupportedCertVersion``); a ``subjectAltName`` holding the name or address clients dial (the CN is
not used for that: ``--hosts``); a CA with ``basicConstraints CA:TRUE`` and ``keyCertSign``. Leaves get
``CA:FALSE``, ``digitalSignature`` and the extended key usages ``serverAuth`` and ``clientAuth``, so one
certificate both listens and connects. Keys are ECDSA P-256 in PKCS#8 PEM, created with mode 0600
(never wider, not even for an instant).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID, ObjectIdentifier

from cmda.scenario.ids import compact, expand
from cmda.transport.security import (
    COORDINATOR,
    SHARD_PREFIX,
    NodeFiles,
    RunCerts,
    agent_identity,
    check_id,
    host_identity,
    node_files,
    observer_identity,
)

# a private extension of host certificates: the agents the host speaks for, as a selection (a1-a250,a7) in a
# DER UTF8String; non-critical, so TLS stacks that do not know it ignore it (2.25: a UUID-derived arc)
HOSTED_AGENTS = ObjectIdentifier("2.25.329800735698586629295641978511506172918")

DEFAULT_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")
DEFAULT_DAYS = 30.0


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cmda run")])


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _usage(*, sign_certs: bool) -> x509.KeyUsage:
    return x509.KeyUsage(digital_signature=not sign_certs, content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, key_cert_sign=sign_certs, crl_sign=sign_certs,
                         encipher_only=False, decipher_only=False)


def make_ca(cn: str = "cmda-run-ca", *, days: float = DEFAULT_DAYS,
            now: dt.datetime | None = None) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    now = now or dt.datetime.now(dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_usage(sign_certs=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def _utf8(text: str) -> bytes:
    """DER of an ASN.1 UTF8String."""
    b = text.encode()
    n = len(b)
    length = bytes([n]) if n < 0x80 else bytes([0x80 | ((n.bit_length() + 7) // 8)]) + n.to_bytes(
        (n.bit_length() + 7) // 8, "big")
    return b"\x0c" + length + b


def _from_utf8(der: bytes) -> str:
    if not der or der[0] != 0x0C:
        raise ValueError("expected a DER UTF8String")
    n, i = der[1], 2
    if n & 0x80:
        k = n & 0x7F
        n, i = int.from_bytes(der[2:2 + k], "big"), 2 + k
    return der[i:i + n].decode()


def host_agents(cert_path: str | os.PathLike[str]) -> tuple[str, ...]:
    """The agents a host certificate speaks for (its HOSTED_AGENTS extension); () when it has none."""
    c = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    try:
        ext = c.extensions.get_extension_for_oid(HOSTED_AGENTS)
    except x509.ExtensionNotFound:
        return ()
    return tuple(expand(_from_utf8(ext.value.value)))


def with_host_agents(rc: RunCerts) -> RunCerts:
    """``rc`` with the agents of each host certificate read from it (:attr:`RunCerts.host_agents`), and of each
    coordinator shard's (:attr:`RunCerts.shard_agents`: the same extension)."""
    return replace(rc, host_agents={h: host_agents(f.cert) for h, f in rc.hosts.items()},
                   shard_agents={k: host_agents(f.cert) for k, f in rc.shards.items()})


def make_leaf(identity: str, ca_cert: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, *,
              hosts: Sequence[str] = DEFAULT_HOSTS, days: float = DEFAULT_DAYS,
              now: dt.datetime | None = None,
              agents: Sequence[str] | None = None) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A v3 leaf with CN ``identity``, valid from 5 minutes ago (clock skew) for ``days`` (at most the CA's);
    ``agents``: a host's, written into its HOSTED_AGENTS extension."""
    check_id(identity, "identity")
    now = now or dt.datetime.now(dt.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    builder = x509.CertificateBuilder()
    if agents is not None:
        if expand(compact(list(agents))) != list(agents):
            raise ValueError(f"host {identity}: expected agent ids that read back from a selection, got "
                             f"{list(agents)[:8]} (an id that looks like a range, e.g. a1-a2)")
        builder = builder.add_extension(x509.UnrecognizedExtension(HOSTED_AGENTS, _utf8(compact(list(agents)))),
                                        critical=False)
    cert = (builder
            .subject_name(_name(identity)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_usage(sign_certs=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_san(hosts), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert, key


def _write(path: Path, data: bytes, mode: int) -> None:
    """Replace ``path`` by ``data`` with ``mode`` from the start (the file is created with it, then renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # the umask may only have narrowed it
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _pem_key(k: ec.EllipticCurvePrivateKey) -> bytes:
    return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def write_node(dir: Path, identity: str, ca_cert: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, *,
               hosts: Sequence[str] = DEFAULT_HOSTS, days: float = DEFAULT_DAYS,
               keys: dict[str, bytes] | None = None, agents: Sequence[str] | None = None) -> NodeFiles:
    """The node's certificate in ``dir``; its private key too, or only into ``keys`` (identity -> PEM) when given;
    ``agents``: a host's (:func:`make_leaf`)."""
    cert, key = make_leaf(identity, ca_cert, ca_key, hosts=hosts, days=days, agents=agents)
    nf = node_files(dir, identity)
    if keys is None:
        _write(nf.key, _pem_key(key), 0o600)
    else:
        keys[identity] = _pem_key(key)
        nf = replace(nf, key_pem=keys[identity])
    _write(nf.cert, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return nf


def write_run_certs(dir: str | os.PathLike[str], agents: Iterable[str], observers: Iterable[str] = ("dashboard",), *,
                    hosts: Sequence[str] = (), days: float = DEFAULT_DAYS, keep_ca_key: bool = False,
                    keys: dict[str, bytes] | None = None,
                    agent_hosts: Mapping[str, Sequence[str]] | None = None,
                    shard_agents: Mapping[int, Sequence[str]] | None = None) -> RunCerts:
    """Make ``dir`` (mode 0700) with a fresh CA and one certificate per node; existing files are replaced.

    ``keys`` (a dict): the private keys are put there (identity -> PEM) and never written (``cmda run``
    hands each node its own over an inherited pipe: ``--key-fd``); the returned files carry them in memory.

    ``hosts`` (DNS names or IP addresses) go into every leaf's subjectAltName next to ``localhost`` and
    ``127.0.0.1``: the address agents dial (the coordinator's) must be there; every leaf gets them.

    ``agent_hosts`` (host name -> agent ids): one ``host-<name>`` certificate per host naming its agents;
    those agents get no certificate of their own (one identity per agent).

    ``shard_agents`` (shard k >= 2 -> agent ids): one ``coordinator-s<k>`` certificate per coordinator shard
    naming the agents it serves (shard 1 is the router, ``coordinator``).
    """
    d = Path(dir)
    agent_ids = [check_id(a, "agent id") for a in agents]
    names = [check_id(o, "observer name") for o in observers]
    for a in agent_ids:
        agent_identity(a)  # refuses the id 'coordinator'
    if len(set(agent_ids)) != len(agent_ids) or len(set(names)) != len(names):
        raise ValueError(f"node names: expected each once, got agents {agent_ids} and observers {names}")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    all_hosts = (*DEFAULT_HOSTS, *hosts)
    ca_cert, ca_key = make_ca(days=days)
    _write(d / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    if keep_ca_key:
        _write(d / "ca.key", _pem_key(ca_key), 0o600)

    def node(identity: str) -> NodeFiles:
        return write_node(d, identity, ca_cert, ca_key, hosts=all_hosts, days=days, keys=keys)

    groups = {check_id(h, "host name"): list(ids) for h, ids in (agent_hosts or {}).items()}
    hosted = [a for ids in groups.values() for a in ids]
    if len(set(hosted)) != len(hosted) or not set(hosted) <= set(agent_ids):
        raise ValueError(f"agent hosts: expected each agent of {len(agent_ids)} in at most one host, got "
                         f"{ {h: compact(ids) for h, ids in groups.items()} }")
    own = [a for a in agent_ids if a not in set(hosted)]
    host_files = {h: write_node(d, host_identity(h), ca_cert, ca_key, hosts=all_hosts, days=days, keys=keys,
                                agents=ids) for h, ids in groups.items()}
    shards = {int(k): list(ids) for k, ids in (shard_agents or {}).items()}
    shard_files = {k: write_node(d, f"{SHARD_PREFIX}{k}", ca_cert, ca_key, hosts=all_hosts, days=days, keys=keys,
                                 agents=ids) for k, ids in sorted(shards.items()) if k >= 2}
    return RunCerts(d, d / "ca.pem", node(COORDINATOR), {a: node(agent_identity(a)) for a in own},
                    {o: node(observer_identity(o)) for o in names}, host_files,
                    {h: tuple(ids) for h, ids in groups.items()}, shard_files,
                    {k: tuple(ids) for k, ids in shards.items() if k >= 2})


def cert_identity(cert_path: str | os.PathLike[str]) -> str:
    """The CN of a PEM certificate."""
    c = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return str(c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)
