"""fleetlib.security without sessions: the [security] section, identities, the access-control
table (its decisions evaluated with Zenoh's own key-expression inclusion), certificates and
keys on disk, `fleet check`'s secrets problems, and `fleet secure zenoh-config` accepted by
``zenoh.Config.from_json5``."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from fleet import check as config_cli, secure_cli
from fleetlib import bus, config, security
from fleetlib.errors import ConfigError

FLEET = """\
[[robots]]
name = "robot1"
pose = [0.0, 0.0, 0.0]

[[robots]]
name = "robot2"
pose = [1.0, 0.0, 0.0]

[network]
listen = ["tls/10.202.0.1:7447"]

[security]
mode = "mtls"
"""
IDENTITIES = ["robot1", "robot2", "sim", "operator", "observer", "router"]


@pytest.fixture()
def fleet(tmp_path: Path) -> Path:
    p = tmp_path / "fleet.toml"
    p.write_text(FLEET)
    return p


@pytest.fixture()
def secured(fleet: Path) -> Path:
    security.init_secrets(config.load(fleet), fleet.parent / "secrets")
    return fleet


# -- the fleet file ---------------------------------------------------------------------------


def test_security_defaults_to_none_and_secrets():
    cfg = config.loads('[[robots]]\nname = "a"\npose = [0, 0, 0]\n')
    assert (cfg.security.mode, cfg.security.dir) == ("none", "secrets")


def test_security_mode_typo_is_reported_with_its_line():
    with pytest.raises(ConfigError) as e:
        config.loads(FLEET.replace('mode = "mtls"', 'mode = "mtl"'), "f.toml")
    assert e.value.problems == [("f.toml", 13, "security.mode",
                                 "must be one of 'none', 'mtls', got 'mtl' (did you mean 'mtls'?)")]


def test_mtls_reserves_the_service_identities_and_tls_endpoints():
    text = FLEET.replace('name = "robot2"', 'name = "sim"').replace('"tls/10.202.0.1:7447"', '"udp/10.202.0.1:7447"')
    with pytest.raises(ConfigError) as e:
        config.loads(text, "f.toml")
    got = {(line, path) for _, line, path, _ in e.value.problems}
    assert got == {(6, "robots[1].name"), (10, "network.listen[0]")}
    # the same names and endpoints are fine without TLS
    config.loads(text.replace('mode = "mtls"', 'mode = "none"'))


def test_identities_and_secrets_dir(fleet: Path):
    cfg = config.load(fleet)
    assert security.identities(cfg) == IDENTITIES
    assert security.secrets_dir(cfg, fleet) == fleet.parent / "secrets"
    assert security.fleet_hosts(cfg) == ["127.0.0.1", "::1", "localhost", "10.202.0.1"]


# -- access control ---------------------------------------------------------------------------


def allowed(acl: dict, identity: str, message: str, key: str, flow: str = "ingress") -> bool:
    """Zenoh's decision under default deny with allow rules only: some allow rule of a policy
    whose subject is the identity's common name covers the flow, the message and the key."""
    assert acl["default_permission"] == "deny"
    subjects = {s["id"] for s in acl["subjects"] if identity in s.get("cert_common_names", [])}
    rules = {r["id"]: r for r in acl["rules"]}
    for pol in acl["policies"]:
        if not subjects & set(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            assert r["permission"] == "allow"
            if flow in r["flows"] and message in r["messages"] and any(
                    zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
                return True
    return False


@pytest.fixture()
def acl(fleet: Path) -> dict:
    return security.access_control(config.load(fleet))


def test_acl_is_default_deny_with_one_subject_per_identity_by_common_name(acl):
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [[n] for n in
                                                                 ["robot1", "robot2", "sim", "operator", "observer", "router"]]
    assert all(set(s) == {"id", "cert_common_names"} for s in acl["subjects"])   # never zids or usernames
    assert all(r["permission"] == "allow" for r in acl["rules"])
    # ids are unique, every policy's rules and subjects exist
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    for pol in acl["policies"]:
        assert set(pol["rules"]) <= {r["id"] for r in acl["rules"]}
        assert set(pol["subjects"]) <= {s["id"] for s in acl["subjects"]}


FORGED_BY_ROBOT1 = [
    ("put", "robot/robot2/cmd_vel"), ("put", "robot/*/cmd_vel"), ("put", "robot/**"), ("put", "**"),
    ("put", "robot/robot1/odom"), ("put", "robot/robot1/camera"), ("put", "robot/robot1/*"),
    ("put", "robot/robot1/**"), ("put", "robot/robot2/landmarks"), ("put", "sim/truth/robot1"),
    ("declare_queryable", "robot/robot2/posterior"), ("declare_queryable", "robot/*/posterior"),
    ("reply", "robot/robot2/posterior"), ("liveliness_token", "robot/robot2/alive"),
    ("liveliness_token", "robot/*/alive"), ("delete", "robot/robot2/map"),
    ("declare_subscriber", "**"), ("declare_subscriber", "sim/truth/*"),
]
OWN_BY_ROBOT1 = [
    ("put", "robot/robot1/cmd_vel"), ("put", "robot/robot1/landmarks"), ("put", "robot/robot1/merged"),
    ("put", "robot/robot1/detections"), ("put", "robot/robot1/frame_ack"), ("put", "robot/robot1/stats"),
    ("declare_queryable", "robot/robot1/posterior"), ("reply", "robot/robot1/posterior"),
    ("liveliness_token", "robot/robot1/alive"), ("declare_subscriber", "robot/*/landmarks"),
    ("declare_subscriber", "robot/robot1/odom"), ("query", "robot/robot2/posterior"),
]


@pytest.mark.parametrize("message,key", FORGED_BY_ROBOT1)
def test_a_robot_cannot_speak_for_another_nor_forge_sensors(acl, message, key):
    assert not allowed(acl, "robot1", message, key)


@pytest.mark.parametrize("message,key", OWN_BY_ROBOT1)
def test_a_robot_speaks_for_itself_and_reads_the_robots(acl, message, key):
    assert allowed(acl, "robot1", message, key)


@pytest.mark.parametrize("identity,message,key,ok", [
    ("sim", "put", "robot/robot2/odom", True), ("sim", "put", "robot/robot1/camera", True),
    ("sim", "put", "sim/truth/robot1", True), ("sim", "liveliness_token", "sim/ready", True),
    ("sim", "declare_subscriber", "robot/robot2/cmd_vel", True), ("sim", "liveliness_query", "robot/*/alive", True),
    ("sim", "declare_subscriber", "robot/robot1/frame_ack", True), ("sim", "declare_subscriber", "robot/**", False),
    ("sim", "put", "robot/robot1/cmd_vel", False), ("sim", "put", "robot/robot1/landmarks", False),
    ("sim", "declare_queryable", "robot/robot1/posterior", False),
    ("operator", "put", "robot/robot1/cmd_vel", True), ("operator", "put", "robot/robot2/cmd_vel", True),
    ("operator", "put", "robot/*/cmd_vel", True), ("operator", "put", "robot/robot1/odom", False),
    ("operator", "put", "robot/**", False), ("operator", "liveliness_token", "robot/robot1/alive", False),
    ("observer", "declare_subscriber", "**", True), ("observer", "query", "robot/robot1/posterior", True),
    ("observer", "liveliness_query", "**", True),
    ("observer", "put", "robot/robot1/cmd_vel", False), ("observer", "put", "sim/world", False),
    ("observer", "delete", "**", False), ("observer", "declare_queryable", "robot/robot1/posterior", False),
    ("observer", "reply", "robot/robot1/posterior", False), ("observer", "liveliness_token", "robot/robot1/alive", False),
    ("router", "put", "robot/robot1/odom", True),            # it forwards what it accepted
    ("stranger", "declare_subscriber", "**", False),         # a CA-signed name that is not in the fleet
])
def test_service_identities_table(acl, identity, message, key, ok):
    assert allowed(acl, identity, message, key) is ok


def test_everything_may_be_sent_to_every_identity(acl):
    for ident in IDENTITIES:
        for m in security.ALL_MESSAGES:
            assert allowed(acl, ident, m, "robot/robot1/odom", flow="egress")


def test_acl_is_accepted_by_zenoh(acl):
    c = zenoh.Config()
    c.insert_json5("access_control", json.dumps(acl))
    assert json.loads(c.get_json("access_control/default_permission")) == "deny"


# -- TLS part of the session config ---------------------------------------------------------------


def test_tls_endpoints_and_entries():
    t = bus.TlsFiles(ca="/s/ca.pem", cert="/s/r.pem", key="/s/r.key")
    net = bus.NetConfig(listen=("tcp/127.0.0.1:0",), connect=("tls/127.0.0.1:7447",), tls=t)
    d = bus.config_dict(net)
    assert d["listen"]["endpoints"] == ["tls/127.0.0.1:0"] and d["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert d["scouting"]["multicast"]["enabled"] is False
    assert d["transport"]["link"]["tls"] == {
        "root_ca_certificate": "/s/ca.pem", "listen_private_key": "/s/r.key", "listen_certificate": "/s/r.pem",
        "connect_private_key": "/s/r.key", "connect_certificate": "/s/r.pem", "enable_mtls": True,
        "verify_name_on_connect": False}
    with pytest.raises(ValueError, match="udp/127.0.0.1:1"):
        bus.config_entries(bus.NetConfig(listen=("udp/127.0.0.1:1",), tls=t))
    plain = bus.config_dict(bus.NetConfig())
    assert "transport" not in plain and plain["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]


def test_secure_net_is_the_identity_of_the_fleet(secured: Path):
    cfg = config.load(secured)
    net = security.secure_net(cfg, secured, "robot2", bus.NetConfig())
    assert net.tls == security.tls_files(secured.parent / "secrets", "robot2")
    assert json.loads(net.access_control) == security.access_control(cfg)
    with pytest.raises(ConfigError, match="no identity 'robot9'"):
        security.secure_net(cfg, secured, "robot9", bus.NetConfig())
    none = config.loads(FLEET.replace('mode = "mtls"', 'mode = "none"'))
    assert security.secure_net(none, secured, "anything", bus.NetConfig()) == bus.NetConfig()


# -- certificates and keys on disk ------------------------------------------------------------------


def _cert(p: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(p.read_bytes())


def test_init_writes_a_ca_and_a_private_key_and_certificate_per_identity(secured: Path):
    d = secured.parent / "secrets"
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = {"ca.pem", "ca.key"} | {f"{i}.{ext}" for i in IDENTITIES for ext in ("pem", "key")}
    assert {p.name for p in d.iterdir()} == names
    ca = _cert(d / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for ident in IDENTITIES:
        assert stat.S_IMODE((d / f"{ident}.key").stat().st_mode) == 0o600
        c = _cert(d / f"{ident}.pem")
        assert security.common_name(c) == ident
        c.verify_directly_issued_by(ca)
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.IPAddress)) == {
            ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("::1"), ipaddress.ip_address("10.202.0.1")}
        assert set(san.get_values_for_type(x509.DNSName)) == {ident, "localhost"}
    assert security.check_secrets(config.load(secured), secured) == []


def test_rerun_keeps_every_key_and_adds_a_new_robot(secured: Path):
    d = secured.parent / "secrets"
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    res = security.init_secrets(config.load(secured), d)
    assert set(res.actions.values()) == {"kept"}
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    secured.write_text(FLEET.replace("[network]", '[[robots]]\nname = "robot3"\npose = [2.0, 0.0, 0.0]\n\n[network]'))
    res = security.init_secrets(config.load(secured), d)
    assert {k for k, v in res.actions.items() if v != "kept"} == {"robot3.key", "robot3.pem"}
    assert all((d / k).read_bytes() == v for k, v in before.items())
    assert security.check_secrets(config.load(secured), secured) == []


def test_a_lost_certificate_is_reissued_for_the_kept_key(secured: Path):
    d = secured.parent / "secrets"
    key = (d / "robot1.key").read_bytes()
    (d / "robot1.pem").unlink()
    res = security.init_secrets(config.load(secured), d)
    assert res.actions["robot1.pem"] == "reissued" and res.actions["robot1.key"] == "kept"
    assert (d / "robot1.key").read_bytes() == key


def test_force_replaces_everything_and_nothing_else_does(secured: Path):
    d = secured.parent / "secrets"
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    (d / "ca.key").unlink()
    with pytest.raises(FileExistsError, match="ca.key is missing"):
        security.init_secrets(config.load(secured), d)
    (d / "robot2.key").write_text("not a key")
    (d / "ca.key").write_bytes(before["ca.key"])
    with pytest.raises(ValueError, match="robot2.key is not a PEM private key"):
        security.init_secrets(config.load(secured), d)
    assert (d / "robot2.key").read_text() == "not a key"
    res = security.init_secrets(config.load(secured), d, force=True)
    assert set(res.actions.values()) == {"replaced"}
    after = {p.name: p.read_bytes() for p in d.iterdir()}
    assert all(after[k] != v for k, v in before.items())
    assert all(stat.S_IMODE((d / f"{i}.key").stat().st_mode) == 0o600 for i in IDENTITIES)


def test_secure_init_command_refuses_to_overwrite(secured: Path, capsys):
    d = secured.parent / "secrets"
    (d / "ca.pem").unlink()
    assert secure_cli.main(["init", str(secured)]) == 2
    assert "use --force" in capsys.readouterr().err
    assert secure_cli.main(["init", str(secured), "--force"]) == 0
    assert "replaced" in capsys.readouterr().out


# -- fleet check ---------------------------------------------------------------------------------------


def _check(fleet: Path, capsys, *extra: str) -> tuple[int, list[str]]:
    rc = config_cli.check_main([str(fleet), *extra])
    return rc, [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith(str(fleet))]


def test_fleet_check_reports_missing_secrets_at_the_security_section(fleet: Path, capsys):
    rc, lines = _check(fleet, capsys)
    assert rc == 2
    assert lines == [f"{fleet}:12: security.dir: {fleet.parent / 'secrets'}: no such directory "
                     f"(run `fleet secure init {fleet}`)"]


def test_fleet_check_reports_each_broken_secret(secured: Path, capsys):
    d = secured.parent / "secrets"
    assert _check(secured, capsys) == (0, [])
    (d / "sim.pem").unlink()
    (d / "operator.key").write_text("garbage")
    os.chmod(d / "robot2.key", 0o644)
    (d / "observer.pem").write_bytes((d / "robot1.pem").read_bytes())        # another identity's certificate
    other = security.init_secrets(config.load(secured), secured.parent / "other")
    (d / "router.pem").write_bytes((other.directory / "router.pem").read_bytes())   # another CA
    old = security.make_identity_cert("robot1", security._load_key(d / "robot1.key").public_key(),
                                      _cert(d / "ca.pem"), security._load_key(d / "ca.key"),
                                      now=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=900))
    (d / "robot1.pem").write_bytes(security.cert_pem(old))                   # expired
    rc, lines = _check(secured, capsys)
    assert rc == 2
    msgs = sorted(ln.split(": ", 2)[2] for ln in lines)
    assert all(ln.startswith(f"{secured}:12: security.dir: ") for ln in lines)
    assert msgs == sorted([
        f"{d}/operator.key: not a PEM private key",
        f"{d}/robot2.key: others may read this private key (mode 0644); run chmod 600 {d}/robot2.key",
        f"{d}/sim.pem: missing (run `fleet secure init {secured}`)",
        f"{d}/observer.pem: is the certificate of 'robot1', not 'observer'",
        f"{d}/router.pem: not signed by the fleet CA (ca.pem); re-run `fleet secure init`",
        msgs[[m.startswith(f"{d}/robot1.pem: is not valid now") for m in msgs].index(True)],
    ])
    # one host holds one identity: check only that one
    assert _check(secured, capsys, "--identity", "robot2")[0] == 2
    (d / "robot2.key").chmod(0o600)
    assert _check(secured, capsys, "--identity", "robot2") == (0, [])


def test_a_key_that_does_not_match_its_certificate(secured: Path, capsys):
    d = secured.parent / "secrets"
    (d / "robot1.key").write_bytes((d / "robot2.key").read_bytes())
    rc, lines = _check(secured, capsys, "--identity", "robot1")
    assert rc == 2 and lines == [f"{secured}:12: security.dir: {d}/robot1.pem: does not match robot1.key"]


# -- fleet secure zenoh-config ----------------------------------------------------------------------------


def test_zenoh_config_is_json5_zenoh_accepts(secured: Path, capsys):
    assert secure_cli.main(["zenoh-config", str(secured), "--identity", "operator",
                            "--connect", "tls/127.0.0.1:7447", "--mode", "client"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("//")
    c = zenoh.Config.from_json5(text)
    get = lambda p: json.loads(c.get_json(p))   # noqa: E731
    d = secured.parent / "secrets"
    assert get("mode") == "client" and get("connect/endpoints") == ["tls/127.0.0.1:7447"]
    assert get("scouting/multicast/enabled") is False
    assert get("transport/link/tls/enable_mtls") is True
    assert get("transport/link/tls/connect_certificate") == str((d / "operator.pem").absolute())
    assert get("transport/link/tls/connect_private_key") == str((d / "operator.key").absolute())
    assert get("access_control/default_permission") == "deny"


def test_zenoh_config_defaults_to_the_fleet_endpoint_and_refuses_without_mtls(secured: Path, capsys):
    assert secure_cli.main(["zenoh-config", str(secured), "--identity", "robot1"]) == 0
    c = zenoh.Config.from_json5(capsys.readouterr().out)
    assert json.loads(c.get_json("connect/endpoints")) == ["tls/10.202.0.1:7447"]
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/127.0.0.1:0"]
    secured.write_text(FLEET.replace('mode = "mtls"', 'mode = "none"'))
    with pytest.raises(ConfigError, match="security.mode"):
        secure_cli.main(["zenoh-config", str(secured), "--identity", "robot1"])
