"""Fleet security: identities, a certificate authority, one key and certificate per
identity, the access-control rules, and the TLS + access-control part of a Zenoh config.

Model (docs in README, "A secure fleet"):
- **Identities** come from the fleet file: every robot's name, plus ``sim`` (the simulator),
  ``operator`` (drives robots), ``observer`` (reads: keys, echo, recorder, viewer) and
  ``router`` (a Zenoh router that forwards between clients).
- **Mutual TLS**: every link is ``tls/...``; each process presents its identity's certificate
  (common name = the identity) and accepts only peers whose certificate the fleet's CA signed.
  Peer names are not checked against the endpoint's host (``verify_name_on_connect`` off):
  agents reach each other on ephemeral addresses learnt by gossip, in namespaces and
  containers whose addresses the CA cannot know in advance. Who a peer *is* comes from its
  certificate (CA-signed, common name), and what it may do from the access-control rules
  below, so a process that answers on an unexpected address can do no more than its own
  identity allows. Certificates still carry loopback and the fleet file's IP addresses as
  subject alternative names, for outside TLS tools that do check names.
- **Access control** (Zenoh's ``access_control``), the same table in every process, enforced
  by each process on its own links (peer mode) and by the router (client mode):
  ``default_permission = "deny"``, subjects by certificate common name, allow-lists only
  (a deny on top of an allow is bypassed by wildcard puts such as ``robot/*/cmd_vel``).
  What a subject may *send* (ingress) is listed per identity (``access_control``); what it
  may *receive* (egress) is everything, confidentiality inside the fleet is not a goal.

Pure: ``identities``, ``access_control``, ``tls_files``, the certificate builders
(``new_key``, ``make_ca``, ``make_identity_cert``). I/O on the secrets directory only:
``init_secrets``, ``check_secrets``, ``secure_net``.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from . import keys
from .bus import NetConfig, TlsFiles, endpoint_host
from .config import SERVICE_IDENTITIES, FleetCfg, PathProblem, locate_lines
from .errors import ConfigError

# -- identities ---------------------------------------------------------------------------

SIM, OPERATOR, OBSERVER, ROUTER = SERVICE_IDENTITIES
CA_CERT = "ca.pem"
CA_KEY = "ca.key"              # the CA's private key: stays with the operator, never on a fleet host
CA_VALID_DAYS = 3650
CERT_VALID_DAYS = 825          # the longest leaf lifetime common TLS clients accept
CLOCK_SKEW = _dt.timedelta(hours=1)   # certificates are valid from an hour before they are made
LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


def identities(cfg: FleetCfg) -> list[str]:
    """Every identity of the fleet: the robots in file order, then sim, operator, observer, router."""
    return [r.name for r in cfg.robots] + list(SERVICE_IDENTITIES)


def secrets_dir(cfg: FleetCfg, fleet_path: str | os.PathLike[str]) -> Path:
    """``security.dir``, relative to the fleet file's directory unless absolute."""
    d = Path(os.path.expanduser(cfg.security.dir))
    return d if d.is_absolute() else Path(fleet_path).parent / d


def tls_files(directory: str | os.PathLike[str], identity: str) -> TlsFiles:
    """The three files one identity's sessions use (absolute paths: children may chdir)."""
    d = Path(directory).absolute()
    return TlsFiles(ca=str(d / CA_CERT), cert=str(d / f"{identity}.pem"), key=str(d / f"{identity}.key"))


def fleet_hosts(cfg: FleetCfg) -> list[str]:
    """Hosts named in the fleet file's endpoints, loopback first (for the certificates' SANs)."""
    out = list(LOOPBACK_HOSTS)
    for ep in [*cfg.network.listen, *cfg.network.connect]:
        h = endpoint_host(ep)
        if h and h not in out and h not in ("0.0.0.0", "::"):
            out.append(h)
    return out


def fleet_connect(cfg: FleetCfg) -> list[str]:
    """Where a process joins the fleet: ``network.connect``, else the simulator's ``network.listen``."""
    eps = list(cfg.network.connect) or [ep for ep in cfg.network.listen if not ep.endswith(":0")]
    return eps[:1] if not cfg.network.connect else eps


# -- access control -----------------------------------------------------------------------

SPEAK = ("put", "delete", "declare_queryable", "reply", "liveliness_token")
LISTEN = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
ALL_MESSAGES = SPEAK + LISTEN

# What an agent publishes, answers and declares about itself: robot/<name>/<topic>. An explicit
# list (an allow on robot/<name>/** with denies for odom and camera would let a wildcard put
# such as robot/<name>/* through).
ROBOT_TOPICS = (keys.cmd_vel, keys.detections, keys.beacon, keys.landmarks, keys.map_, keys.merged, keys.posterior,
                keys.alive, keys.pose, keys.stats, keys.frame_ack)


def _rule(rid: str, messages: Sequence[str], key_exprs: Sequence[str], flows: Sequence[str] = ("ingress",)) -> dict:
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(key_exprs)}


def access_control(cfg: FleetCfg) -> dict:
    """Zenoh's ``access_control`` section for the fleet: default deny, allow-lists per identity.

    Ingress (what a link's remote identity may send to this process):
    - robot X: put, delete, declare queryables, reply, declare liveliness tokens on its own
      keys only (``robot/X/<topic>`` for the agent's topics, never odom or camera); subscribe,
      query and watch liveliness on ``robot/**``;
    - sim: put ``robot/*/odom``, ``robot/*/camera``; put, queryables, replies and tokens on
      ``sim/**``; subscribe to ``robot/*/cmd_vel`` and ``robot/*/frame_ack`` (lockstep), watch
      and query the agents' ``robot/*/alive`` tokens;
    - operator: put ``robot/*/cmd_vel``;
    - observer: subscribe, query and watch liveliness on everything, send nothing;
    - router: everything (it forwards what it accepted under these same rules).
    Egress: every message to every fleet identity (Zenoh delivers nothing under a default deny
    unless the sending side allows it too).
    """
    robots = [r.name for r in cfg.robots]
    rules = [
        _rule("egress-all", ALL_MESSAGES, [keys.EVERYTHING], flows=("egress",)),
        _rule("robot-listen", LISTEN, [keys.ALL_ROBOTS]),
        _rule("sim-sensors", ("put",), [keys.ALL_ROBOTS_ODOM, keys.ALL_ROBOTS_CAMERA]),
        _rule("sim-own", SPEAK, [keys.ALL_SIM]),
        _rule("sim-commands", ("declare_subscriber",), [keys.ALL_ROBOTS_CMD_VEL, keys.ALL_ROBOTS_FRAME_ACK]),
        _rule("sim-presence", ("declare_liveliness_subscriber", "liveliness_query"), [keys.ALL_ROBOTS_ALIVE]),
        _rule("operator-drive", ("put",), [keys.ALL_ROBOTS_CMD_VEL]),
        _rule("observer-listen", LISTEN, [keys.EVERYTHING]),
        _rule("router-forward", ALL_MESSAGES, [keys.EVERYTHING]),
    ]
    rules += [_rule(f"robot-own-{n}", SPEAK, [topic(n) for topic in ROBOT_TOPICS]) for n in robots]
    grants = {n: [f"robot-own-{n}", "robot-listen"] for n in robots}
    grants[SIM] = ["sim-sensors", "sim-own", "sim-commands", "sim-presence"]
    grants[OPERATOR] = ["operator-drive"]
    grants[OBSERVER] = ["observer-listen"]
    grants[ROUTER] = ["router-forward"]
    subjects = [{"id": f"cn-{n}", "cert_common_names": [n]} for n in grants]
    policies = [{"id": f"policy-{n}", "rules": ["egress-all", *g], "subjects": [f"cn-{n}"]} for n, g in grants.items()]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# -- sessions -----------------------------------------------------------------------------


def secure_net(cfg: FleetCfg, fleet_path: str | os.PathLike[str], identity: str, net: NetConfig) -> NetConfig:
    """``net`` as ``identity`` of the fleet: with ``security.mode = "mtls"`` its TLS files and the
    fleet's access control (ConfigError naming the fleet file when the identity is unknown or
    its secrets are missing or broken); with ``"none"`` unchanged."""
    if cfg.security.mode != "mtls":
        return net
    known = identities(cfg)
    if identity not in known:
        raise ConfigError([("<command line>", 0, "--identity",
                            f"no identity {identity!r} in {fleet_path} (identities: {', '.join(known)})")])
    problems = check_secrets(cfg, fleet_path, [identity])
    if problems:
        raise ConfigError(with_lines(fleet_path, problems))
    return replace(net, tls=tls_files(secrets_dir(cfg, fleet_path), identity),
                   access_control=json.dumps(access_control(cfg)))


def with_lines(fleet_path: str | os.PathLike[str], problems: Iterable[PathProblem]) -> list[tuple[str, int, str, str]]:
    """(file, line, path, message) for (path, message) problems of a fleet file."""
    name = os.fspath(fleet_path)
    try:
        lines = locate_lines(Path(name).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        lines = {}

    def line_of(path: str) -> int:
        while path:
            if path in lines:
                return lines[path]
            path = path.rpartition(".")[0]
        return 1

    return [(name, line_of(p), p, m) for p, m in problems]


# -- certificates (pure: no files) ----------------------------------------------------------


def new_key():
    """A fresh private key: ECDSA on NIST P-256 (small, fast, accepted by Zenoh's TLS)."""
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str, org: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, org),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def make_ca(ca_key, fleet_name: str, now: _dt.datetime | None = None):
    """A self-signed CA certificate for the fleet (may sign leaf certificates only)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    now = now or _dt.datetime.now(_dt.timezone.utc)
    name = _name(f"{fleet_name} fleet CA", "mrslam")
    pub = ca_key.public_key()
    return (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(pub)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW).not_valid_after(now + _dt.timedelta(days=CA_VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(pub), critical=False)
        .sign(ca_key, hashes.SHA256())
    )


def _san(identity: str, hosts: Iterable[str]):
    from cryptography import x509

    names: list = [x509.DNSName(identity)]
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    seen, out = set(), []
    for n in names:
        if n not in seen:
            seen.add(n)
            out.append(n)
    return x509.SubjectAlternativeName(out)


def make_identity_cert(identity: str, public_key, ca_cert, ca_key, hosts: Iterable[str] = LOOPBACK_HOSTS,
                       now: _dt.datetime | None = None):
    """The certificate of one identity: common name = the identity, signed by the fleet CA,
    usable by both ends of a link (peers listen and connect), SANs for ``hosts``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = now or _dt.datetime.now(_dt.timezone.utc)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    return (
        x509.CertificateBuilder()
        .subject_name(_name(identity, "mrslam")).issuer_name(ca_cert.subject).public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW).not_valid_after(now + _dt.timedelta(days=CERT_VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(_san(identity, hosts), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )


def common_name(cert) -> str | None:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else None


def key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _same_key(public_a, public_b) -> bool:
    from cryptography.hazmat.primitives import serialization

    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return public_a.public_bytes(*fmt) == public_b.public_bytes(*fmt)


# -- files ----------------------------------------------------------------------------------


def _write_private(path: Path, data: bytes, force: bool) -> None:
    """Write a private key with mode 0600, atomically; never over an existing file without force."""
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists (use --force to replace it)")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _load_key(path: Path):
    from cryptography.hazmat.primitives import serialization

    return serialization.load_pem_private_key(path.read_bytes(), password=None)


def _load_cert(path: Path):
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


@dataclass
class InitResult:
    """What ``init_secrets`` did to each file: "created", "kept" or "replaced" (with --force),
    or "reissued" (a certificate for an existing key)."""

    directory: Path
    actions: dict[str, str]


def init_secrets(cfg: FleetCfg, out_dir: str | os.PathLike[str], *, fleet_name: str = "fleet",
                 force: bool = False, hosts: Sequence[str] = ()) -> InitResult:
    """Create the CA and one key + certificate per identity in ``out_dir`` (mode 0700).

    Existing keys are kept unless ``force``: re-running adds the identities that are missing
    (a new robot) with the existing CA, and re-issues the certificate of a kept key when the
    certificate is missing, expired, from another CA or for another name. A CA certificate
    without its key (or the reverse) cannot sign anything: that is an error unless ``force``,
    which replaces the CA and every key. Raises ``FileExistsError`` / ``ValueError``.
    """
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    actions: dict[str, str] = {}
    all_hosts = list(dict.fromkeys([*fleet_hosts(cfg), *hosts]))
    ca_cert_p, ca_key_p = d / CA_CERT, d / CA_KEY
    if not force and (ca_cert_p.exists() or ca_key_p.exists()):
        if not (ca_cert_p.exists() and ca_key_p.exists()):
            missing = ca_key_p if ca_cert_p.exists() else ca_cert_p
            raise FileExistsError(f"{missing} is missing but {ca_cert_p if missing == ca_key_p else ca_key_p} exists: "
                                  "the CA cannot sign new certificates (use --force for a new CA and new keys)")
        try:
            ca_key, ca_cert = _load_key(ca_key_p), _load_cert(ca_cert_p)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{ca_key_p} or {ca_cert_p} is not PEM; not replacing them (use --force)") from e
        if not _same_key(ca_key.public_key(), ca_cert.public_key()):
            raise ValueError(f"{ca_key_p} does not belong to {ca_cert_p} (use --force for a new CA)")
        actions[CA_KEY] = actions[CA_CERT] = "kept"
    else:
        replaced = ca_key_p.exists()
        ca_key = new_key()
        ca_cert = make_ca(ca_key, fleet_name)
        _write_private(ca_key_p, key_pem(ca_key), force=True)
        _write_public(ca_cert_p, cert_pem(ca_cert))
        actions[CA_KEY] = actions[CA_CERT] = "replaced" if replaced else "created"
    for ident in identities(cfg):
        key_p, cert_p = d / f"{ident}.key", d / f"{ident}.pem"
        if key_p.exists() and not force:
            try:
                key = _load_key(key_p)
            except (ValueError, TypeError) as e:
                raise ValueError(f"{key_p} is not a PEM private key; not replacing it (use --force)") from e
            actions[key_p.name] = "kept"
        else:
            replaced = key_p.exists()
            key = new_key()
            _write_private(key_p, key_pem(key), force=True)
            actions[key_p.name] = "replaced" if replaced else "created"
        if actions[key_p.name] == "kept" and cert_p.exists() and not _cert_problem(cert_p, ident, ca_cert, key):
            actions[cert_p.name] = "kept"
            continue
        existed = cert_p.exists()
        _write_public(cert_p, cert_pem(make_identity_cert(ident, key.public_key(), ca_cert, ca_key, all_hosts)))
        actions[cert_p.name] = ("reissued" if actions[key_p.name] == "kept" else
                                "replaced" if existed else "created")
    return InitResult(d, actions)


def _cert_problem(cert_p: Path, identity: str, ca_cert, key=None, now: _dt.datetime | None = None) -> str | None:
    """Why ``cert_p`` is not a valid certificate of ``identity`` under ``ca_cert`` (or None)."""
    from cryptography.exceptions import InvalidSignature

    try:
        cert = _load_cert(cert_p)
    except ValueError as e:
        return f"not a PEM certificate ({e})"
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        return "not signed by the fleet CA (ca.pem); re-run `fleet secure init`"
    cn = common_name(cert)
    if cn != identity:
        return f"is the certificate of {cn!r}, not {identity!r}"
    now = now or _dt.datetime.now(_dt.timezone.utc)
    if not (cert.not_valid_before_utc <= now <= cert.not_valid_after_utc):
        return (f"is not valid now (valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                f"{cert.not_valid_after_utc:%Y-%m-%d}); re-issue it with `fleet secure init`")
    if key is not None and not _same_key(key.public_key(), cert.public_key()):
        return f"does not match {identity}.key"
    return None


def check_secrets(cfg: FleetCfg, fleet_path: str | os.PathLike[str], names: Sequence[str] | None = None
                  ) -> list[PathProblem]:
    """Problems with the secrets of ``names`` (default: every identity) as (path, message):
    missing, unreadable or malformed files, certificates not from the fleet CA or for another
    name, expired, keys that do not match their certificate or that others may read."""
    d = secrets_dir(cfg, fleet_path)
    where = "security.dir"
    hint = f"run `fleet secure init {fleet_path}`"
    if not d.is_dir():
        return [(where, f"{d}: no such directory ({hint})")]
    out: list[PathProblem] = []

    def read(path: Path, loader, what: str):
        if not path.exists():
            out.append((where, f"{path}: missing ({hint})"))
            return None
        try:
            return loader(path)
        except PermissionError as e:
            out.append((where, f"{path}: unreadable ({e.strerror})"))
        except IsADirectoryError:
            out.append((where, f"{path}: is a directory, not {what}"))
        except (ValueError, TypeError, UnsupportedAlgorithm):
            out.append((where, f"{path}: not {what}"))
        except OSError as e:
            out.append((where, f"{path}: unreadable ({e.strerror or e})"))
        return None

    def private_mode(path: Path) -> None:
        try:
            mode = stat.S_IMODE(path.stat().st_mode)
        except OSError:
            return
        if mode & 0o077:
            out.append((where, f"{path}: others may read this private key (mode {mode:04o}); run chmod 600 {path}"))

    from cryptography import x509
    from cryptography.exceptions import UnsupportedAlgorithm

    ca = read(d / CA_CERT, _load_cert, "a PEM certificate")
    if ca is not None:
        try:
            bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
            if not bc.ca:
                out.append((where, f"{d / CA_CERT}: not a CA certificate"))
                ca = None
        except x509.ExtensionNotFound:
            out.append((where, f"{d / CA_CERT}: not a CA certificate (no basic constraints)"))
            ca = None
    if (d / CA_KEY).exists():
        private_mode(d / CA_KEY)
    for ident in (identities(cfg) if names is None else names):
        key_p, cert_p = d / f"{ident}.key", d / f"{ident}.pem"
        key = read(key_p, _load_key, "a PEM private key")
        if key is not None:
            private_mode(key_p)
        if read(cert_p, _load_cert, "a PEM certificate") is not None and ca is not None:
            why = _cert_problem(cert_p, ident, ca, key)
            if why:
                out.append((where, f"{cert_p}: {why}"))
    return out
