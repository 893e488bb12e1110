"""cmda.transport.certs and the pure parts of cmda.transport.security: what ``cmda certs`` writes, what the
router's ACL allows, one session id per certificate (the Zenoh side is tests/integration/test_security.py)."""

from __future__ import annotations

import stat

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from cmda.transport import security
from cmda.transport.certs import cert_identity, write_run_certs


@pytest.fixture(scope="module")
def rc(tmp_path_factory):
    return write_run_certs(tmp_path_factory.mktemp("c") / "certs", ["a1", "a2"], ["dashboard", "launcher"],
                           hosts=["192.0.2.10", "coord.example"], days=2)


def _load(path):
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_layout_modes_and_no_ca_key(rc):
    d = rc.dir
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    assert not (d / "ca.key").exists()
    keys = sorted(p.name for p in d.glob("*.key"))
    assert keys == ["agent-a1.key", "agent-a2.key", "coordinator.key", "observer-dashboard.key",
                    "observer-launcher.key"]
    assert all(stat.S_IMODE((d / k).stat().st_mode) == 0o600 for k in keys)
    again = security.load_run_certs(d)
    assert sorted(again.agents) == ["a1", "a2"] and sorted(again.observers) == ["dashboard", "launcher"]


def test_leaves_are_v3_with_the_extensions_rustls_needs(rc):
    ca = _load(rc.ca)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for n in (rc.coordinator, *rc.agents.values(), *rc.observers.values()):
        c = _load(n.cert)
        assert c.version == x509.Version.v3 and c.issuer == ca.subject
        assert cert_identity(n.cert) == n.identity
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "coord.example"}
        assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "192.0.2.10"}
        assert c.not_valid_after_utc <= ca.not_valid_after_utc


def test_a_group_readable_key_is_refused(tmp_path):
    rc = write_run_certs(tmp_path / "c", ["a1"], [])
    rc.agents["a1"].key.chmod(0o640)
    with pytest.raises(PermissionError, match="0600"):
        security.client_settings(rc.ca, rc.agents["a1"], ["tls/127.0.0.1:7447"])


def test_session_ids_are_per_certificate_and_well_formed(rc):
    zids = {security.zid_for_cert(n.cert) for n in (rc.coordinator, *rc.agents.values(), *rc.observers.values())}
    assert len(zids) == 5
    assert all(len(z) == 32 and z[0] != "0" and int(z, 16) >= 0 for z in zids)
    assert security.zid_for_cert(rc.agents["a1"].cert) == security.zid_for_cert(rc.agents["a1"].cert)


def _allowed(acl, subject_cn, flow, message, key):
    from cmda.wire.keys import matches

    sid = {s["id"] for s in acl["subjects"] if subject_cn in s["cert_common_names"]}
    rules = {r for p in acl["policies"] if set(p["subjects"]) & sid for r in p["rules"]}
    return any(r["id"] in rules and flow in r["flows"] and message in r["messages"]
               and any(matches(ke, key) for ke in r["key_exprs"]) for r in acl["rules"])


def test_the_acl_lets_each_identity_do_only_its_part(rc):
    ids = security.identities_from_certs(rc, ["a1", "a2"])
    acl = security.build_acl("r1", ids)
    assert acl["default_permission"] == "deny"
    assert all(set(s) == {"id", "cert_common_names", "zids"} and len(s["zids"]) == 1 for s in acl["subjects"])
    a1, dash = "agent-a1", "observer-dashboard"
    assert _allowed(acl, a1, "ingress", "put", "cmda/r1/obs/a1")
    assert _allowed(acl, a1, "ingress", "put", "cmda/r1/tel/agent/a1")
    assert _allowed(acl, a1, "egress", "put", "cmda/r1/cmd/a1")
    for key in ("cmda/r1/obs/a2", "cmda/r1/cmd/a1", "cmda/r1/cmd/a2", "cmda/r1/tel/design/a1",
                "cmda/r1/tel/agent/a2", "cmda/r2/obs/a1"):
        assert not _allowed(acl, a1, "ingress", "put", key), key
    assert not _allowed(acl, a1, "egress", "put", "cmda/r1/cmd/a2")
    assert not _allowed(acl, a1, "ingress", "liveliness_token", "cmda/r1/alive/coordinator/0123456789abcdef")
    assert _allowed(acl, a1, "ingress", "liveliness_token", "cmda/r1/alive/agent/a1")
    assert not _allowed(acl, a1, "ingress", "liveliness_token", "cmda/r1/alive/agent/a2")
    # observers: read telemetry, announce a dashboard, never put
    assert _allowed(acl, dash, "egress", "put", "cmda/r1/tel/agent/a1")
    assert _allowed(acl, dash, "ingress", "liveliness_token", "cmda/r1/alive/dashboard/123-abcdef")
    assert not _allowed(acl, dash, "egress", "put", "cmda/r1/cmd/a1")
    assert not _allowed(acl, dash, "egress", "put", "cmda/r1/obs/a1")
    for key in ("cmda/r1/tel/agent/a1", "cmda/r1/cmd/a1", "cmda/r1/obs/a1"):
        assert not _allowed(acl, dash, "ingress", "put", key)
    assert not _allowed(acl, dash, "ingress", "liveliness_token", "cmda/r1/alive/coordinator/0123456789abcdef")
    # nobody but the router's own session (never checked on ingress) may put commands
    assert not any(_allowed(acl, s["cert_common_names"][0], "ingress", "put", "cmda/r1/cmd/a1")
                   for s in acl["subjects"])


def test_settings_are_tls_only_with_mtls_and_no_shared_memory(rc):
    r = security.router_settings("r1", rc, ["tls/127.0.0.1:7447"], ["a1", "a2"], size_limits={"obs/*": 512})
    c = security.client_settings(rc.ca, rc.agents["a1"], ["tls/127.0.0.1:7447"])
    for s in (r, c):
        assert s["transport/link/protocols"] == ["tls"] and s["transport/link/tls/enable_mtls"] is True
        assert s["transport/shared_memory/enabled"] is False and s["scouting/multicast/enabled"] is False
        assert s["transport/link/tls/verify_name_on_connect"] is True
    assert r["mode"] == "router" and r["transport/unicast/max_links"] == 1
    assert r["id"] == security.zid_for_cert(rc.coordinator.cert) and c["id"] == security.zid_for_cert(
        rc.agents["a1"].cert)
    assert r["low_pass_filter"][0]["size_limit"] == 512
    with pytest.raises(ValueError, match="tls/"):
        security.client_settings(rc.ca, rc.agents["a1"], ["tcp/127.0.0.1:7447"])


def test_sessions_are_classified_against_the_certificates(rc):
    ids = security.identities_from_certs(rc, ["a1", "a2"]).expected()
    s = security.Sessions(ids)
    z1 = ids["agent-a1"]
    s, ev = security.on_link(s, z1, "agent-a1", True)
    assert ev.kind == security.BOUND and s.seen == {"agent-a1"}
    s, ev = security.on_link(s, "abcdef0123456789abcdef0123456789", "agent-a1", True)
    assert ev.kind == security.IMPOSTOR and ev.level == "warn" and s.impostor_attempts == 1
    s, ev = security.on_link(s, "bbcdef0123456789abcdef0123456789", "someone", True)
    assert ev.kind == security.UNKNOWN and s.unknown_sessions == 1
    s, ev = security.on_link(s, z1, "agent-a1", False)
    assert not ev.up and s.seen == {"agent-a1"} and z1 not in s.connected
