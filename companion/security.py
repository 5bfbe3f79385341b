"""The swarm's PKI, zenoh TLS and access control, and signed ground commands (docs/security.md).

Identities (the certificate's common name, CN):

    ground          the ground station: ``companion ctl``, ``sim-harness swarm``'s ground
    mocap-bridge    ``companion mocap-bridge`` (publishes mocap)
    router          the zenoh router(s)
    drone-<id>      the daemon of agent <id>

``companion keys init`` (:func:`init_keys`) makes one Ed25519 certificate
authority and one Ed25519 key and certificate per identity, and the router's
zenoh config (``router.json5``, also readable by ``zenohd -c``). Every zenoh
session of the swarm then runs mutual TLS: a peer without a certificate from
the swarm CA cannot connect, so it can neither publish nor subscribe. The
router (and every listening daemon) applies zenoh's access control to what
each certificate may publish (:func:`access_control`):

    ground          <prefix>/cmd, <prefix>/ground/**, <prefix>/sim/*/fault
    mocap-bridge    <prefix>/mocap/*, <prefix>/ground/**
    drone-<id>      <prefix>/agent/<id>/{state,health}, its clock-sync queryable
    router          everything (it forwards what it has already admitted)

On top of the transport, each CMD carries a signature by the ground's key
and a strictly increasing counter (:class:`CommandSigner`,
:class:`CommandVerifier`), so a router or a drone that is compromised can
neither forge a command nor replay an old one.

The cryptography is the ``cryptography`` package's (X.509, Ed25519); zenoh's
TLS is rustls's. Nothing here is hand-written crypto.
"""

from __future__ import annotations

import datetime
import importlib
import ipaddress
import json
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable


class _Lazy:
    """Module ``name``, imported at its first attribute access.

    The cryptography package's Rust core costs a daemon about 10 MB of memory;
    a swarm without ``security.enabled`` never touches it, so it is not loaded.
    """

    def __init__(self, name: str) -> None:
        self._name = name

    def __getattr__(self, attr: str):
        return getattr(importlib.import_module(self._name), attr)


x509 = _Lazy("cryptography.x509")
serialization = _Lazy("cryptography.hazmat.primitives.serialization")
ed25519 = _Lazy("cryptography.hazmat.primitives.asymmetric.ed25519")
_exceptions = _Lazy("cryptography.exceptions")

__all__ = [
    "GROUND", "MOCAP_BRIDGE", "ROUTER", "drone", "SecurityError", "Identity", "init_keys", "load_identity",
    "tls_config", "access_control", "router_config", "CommandSigner", "CommandVerifier", "SIGNATURE_TRAILER", "strip_signature",
]

GROUND = "ground"
MOCAP_BRIDGE = "mocap-bridge"
ROUTER = "router"
CA = "ca"

#: The trailer a signed CMD carries after its wire bytes: b"SG", counter (u64, ns), Ed25519 signature (64 bytes).
SIGNATURE_TRAILER = struct.Struct("<2sQ64s")
_TAG = b"SG"


def drone(agent_id: int) -> str:
    return f"drone-{int(agent_id)}"


class SecurityError(RuntimeError):
    """A key, certificate or signature problem; the message names the file or the reason."""


# ------------------------------------------------------------------ PKI
def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(x509.NameOID.COMMON_NAME, cn)])


def _write(path: Path, data: bytes, private: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    fd = os.open(path, flags, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _san(hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def identities(agents: Iterable[int]) -> list[str]:
    return [GROUND, MOCAP_BRIDGE, ROUTER] + [drone(a) for a in agents]


def init_keys(directory: str | os.PathLike, agents: Iterable[int], *, hosts: Iterable[str] = (),
              prefix: str = "swarm", days: int = 3650, listen: str = "tls/0.0.0.0:7447") -> list[Path]:
    """Create the swarm CA, one key + certificate per identity, and ``router.json5`` in ``directory``.

    ``hosts``: names or addresses the router (and listening daemons) are reached at; they go into every
    certificate's subject alternative names with ``localhost`` and ``127.0.0.1`` (zenoh checks the name on
    connect). Refuses to overwrite: an existing file is never replaced (SecurityError names it).
    Returns the files written. ``ca.key`` signs new certificates only: keep it off the vehicles.
    """
    d = Path(directory)
    agents = sorted({int(a) for a in agents})
    names = identities(agents)
    files = [d / f"{CA}.pem", d / f"{CA}.key"] + [d / f"{n}{ext}" for n in names for ext in (".pem", ".key")]
    files.append(d / "router.json5")
    existing = [str(f) for f in files if f.exists()]
    if existing:
        raise SecurityError(f"{existing[0]} exists{f' (and {len(existing) - 1} more)' if len(existing) > 1 else ''}:"
                            f" keys are never overwritten; use an empty directory")
    d.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(minutes=5)
    until = now + datetime.timedelta(days=days)
    ca_key = ed25519.Ed25519PrivateKey.generate()
    ca_cert = (x509.CertificateBuilder().subject_name(_name("companion swarm CA")).issuer_name(_name("companion swarm CA"))
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now).not_valid_after(until)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                            content_commitment=False, key_encipherment=False, data_encipherment=False,
                                            key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
               .sign(ca_key, None))
    pem = serialization.Encoding.PEM
    _write(d / f"{CA}.pem", ca_cert.public_bytes(pem), False)
    _write(d / f"{CA}.key", ca_key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                 serialization.NoEncryption()), True)
    san = ["localhost", "127.0.0.1", *hosts]
    for n in names:
        key = ed25519.Ed25519PrivateKey.generate()
        cert = (x509.CertificateBuilder().subject_name(_name(n)).issuer_name(ca_cert.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(_san([n, *san])), critical=False)
                .add_extension(x509.ExtendedKeyUsage([x509.ExtendedKeyUsageOID.SERVER_AUTH,
                                                      x509.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, None))
        _write(d / f"{n}.pem", cert.public_bytes(pem), False)
        _write(d / f"{n}.key", key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                 serialization.NoEncryption()), True)
    conf = router_config(d, prefix, agents, listen=[listen])
    _write(d / "router.json5", (json.dumps(conf, indent=2) + "\n").encode(), False)
    return files


@dataclass(frozen=True)
class Identity:
    """One identity's files in a keys directory (what a process needs to join the swarm)."""

    directory: Path
    name: str

    @property
    def ca(self) -> Path:
        return self.directory / f"{CA}.pem"

    @property
    def cert(self) -> Path:
        return self.directory / f"{self.name}.pem"

    @property
    def key(self) -> Path:
        return self.directory / f"{self.name}.key"


def _read_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise SecurityError(f"{path}: no such file (run 'companion keys init', and copy this identity's files "
                            f"to this machine)") from None
    except (OSError, ValueError) as exc:
        raise SecurityError(f"{path}: not a PEM certificate ({exc})") from None


def _verify_issued(cert: x509.Certificate, ca: x509.Certificate, path: Path, cn: str) -> None:
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, _exceptions.InvalidSignature):
        raise SecurityError(f"{path}: not issued by this swarm's CA ({ca.subject.rfc4514_string()})") from None
    names = [a.value for a in cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)]
    if names != [cn]:
        raise SecurityError(f"{path}: certificate is for {names[0] if names else '(no CN)'!r}, expected {cn!r}")
    now = datetime.datetime.now(datetime.timezone.utc)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise SecurityError(f"{path}: certificate valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                            f"{cert.not_valid_after_utc:%Y-%m-%d}, not now (is the clock right?)")


def load_identity(directory: str | os.PathLike, name: str) -> Identity:
    """Check that ``directory`` holds the CA and ``name``'s certificate (issued by it) and key."""
    ident = Identity(Path(directory), name)
    ca = _read_cert(ident.ca)
    _verify_issued(_read_cert(ident.cert), ca, ident.cert, name)
    if not ident.key.is_file():
        raise SecurityError(f"{ident.key}: no such file (this identity's private key)")
    return ident


# ------------------------------------------------------------------ zenoh
def tls_config(ident: Identity, *, listen: bool, verify_names: bool = True) -> dict[str, Any]:
    """``transport/link/tls`` for a session of ``ident``: mutual TLS against the swarm CA."""
    t: dict[str, Any] = {
        "root_ca_certificate": str(ident.ca),
        "enable_mtls": True,
        "verify_name_on_connect": bool(verify_names),
        "connect_private_key": str(ident.key),
        "connect_certificate": str(ident.cert),
    }
    if listen:
        t["listen_private_key"] = str(ident.key)
        t["listen_certificate"] = str(ident.cert)
    return t


_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_READ = ["declare_subscriber", "query", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def access_control(prefix: str, agents: Iterable[int]) -> dict[str, Any]:
    """zenoh's ``access_control`` for the swarm: deny by default; per certificate, what it may publish.

    Ingress is what a link's remote may send us. Every identity may subscribe and query under the prefix;
    only the listed keys may be published; the router's own links (router to router) are trusted.
    Egress (what we send to a link) is open: an admitted sample may be delivered to any identity.
    """
    p = prefix
    agents = sorted({int(a) for a in agents})
    rules: list[dict[str, Any]] = [
        {"id": "egress", "messages": _ALL_MESSAGES, "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
        {"id": "read", "messages": _READ, "flows": ["ingress"], "permission": "allow", "key_exprs": [f"{p}/**"]},
        {"id": "router", "messages": _ALL_MESSAGES, "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
        {"id": "ground", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/cmd", f"{p}/ground/**", f"{p}/sim/*/fault"]},
        {"id": "mocap", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/mocap/*", f"{p}/ground/**"]},
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "all", "cert_common_names": identities(agents)},
        {"id": "router", "cert_common_names": [ROUTER]},
        {"id": "ground", "cert_common_names": [GROUND]},
        {"id": "mocap", "cert_common_names": [MOCAP_BRIDGE]},
    ]
    policies: list[dict[str, Any]] = [
        {"rules": ["egress", "read"], "subjects": ["all"]},
        {"rules": ["router"], "subjects": ["router"]},
        {"rules": ["ground"], "subjects": ["ground"]},
        {"rules": ["mocap"], "subjects": ["mocap"]},
    ]
    for a in agents:
        rules.append({"id": f"agent{a}", "messages": ["put", "declare_queryable", "reply"], "flows": ["ingress"],
                      "permission": "allow",
                      "key_exprs": [f"{p}/agent/{a}/state", f"{p}/agent/{a}/health", f"{p}/agent/{a}/time"]})
        subjects.append({"id": f"agent{a}", "cert_common_names": [drone(a)]})
        policies.append({"rules": [f"agent{a}"], "subjects": [f"agent{a}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(directory: str | os.PathLike, prefix: str, agents: Iterable[int], *,
                  listen: Iterable[str] = ("tls/0.0.0.0:7447",), connect: Iterable[str] = (),
                  verify_names: bool = True) -> dict[str, Any]:
    """A zenoh router's whole config (JSON, readable by ``zenohd -c`` and by ``companion.transport.router``)."""
    from companion.transport.zenoh_transport import ROUTER_TX_QUEUE, RX_MAX_MESSAGE_SIZE

    ident = Identity(Path(directory).resolve(), ROUTER)
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_config(ident, listen=True, verify_names=verify_names),
                               "rx": {"max_message_size": RX_MAX_MESSAGE_SIZE},
                               "tx": {"queue": ROUTER_TX_QUEUE}}},
        "access_control": access_control(prefix, agents),
    }


# ------------------------------------------------------------------ signed commands
def _load_private(path: Path) -> ed25519.Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise SecurityError(f"{path}: no such file (the ground's private key signs commands)") from None
    except (OSError, ValueError, TypeError) as exc:
        raise SecurityError(f"{path}: not a PEM private key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise SecurityError(f"{path}: an Ed25519 key is needed (from 'companion keys init')")
    return key


def _signed_bytes(prefix: str, body: bytes, counter: int) -> bytes:
    return b"companion-cmd\x00" + prefix.encode() + b"\x00" + struct.pack("<Q", counter) + body


class CommandSigner:
    """Signs CMD wire bytes with the ground's key. The counter is the ground's clock in ns, made strictly
    increasing, so it survives a restart of the ground station and doubles as a freshness stamp."""

    def __init__(self, ident: Identity, prefix: str, clock=time.time_ns) -> None:
        self._key = _load_private(ident.key)
        self.prefix = prefix
        self._clock = clock
        self._last = 0

    def sign(self, body: bytes) -> bytes:
        counter = max(int(self._clock()), self._last + 1)
        self._last = counter
        sig = self._key.sign(_signed_bytes(self.prefix, body, counter))
        return body + SIGNATURE_TRAILER.pack(_TAG, counter, sig)


def strip_signature(payload: bytes) -> bytes:
    """The CMD wire bytes of a signed or unsigned CMD (for a viewer that shows commands, not obeys them)."""
    n = SIGNATURE_TRAILER.size
    if len(payload) > n and payload[-n:-n + 2] == _TAG:
        return payload[:-n]
    return payload


class CommandVerifier:
    """Checks a signed CMD: the ground's signature (its certificate issued by the swarm CA), a counter above
    the last accepted one, and not older or newer than ``max_age`` s on this clock (so a replay after a daemon
    restart is refused too). :meth:`verify` returns ``(body, None)`` or ``(None, reason)``; an exact repeat
    of the last accepted command (the ground sends each a few times) gives reason ``repeat``."""

    def __init__(self, directory: str | os.PathLike, prefix: str, max_age: float = 2.0) -> None:
        d = Path(directory)
        ca = _read_cert(d / f"{CA}.pem")
        cert = _read_cert(d / f"{GROUND}.pem")
        _verify_issued(cert, ca, d / f"{GROUND}.pem", GROUND)
        pub = cert.public_key()
        if not isinstance(pub, ed25519.Ed25519PublicKey):
            raise SecurityError(f"{d / (GROUND + '.pem')}: an Ed25519 certificate is needed")
        self._pub = pub
        self.prefix = prefix
        self.max_age = float(max_age)
        self.last_counter = 0
        self._last_sig = b""

    def verify(self, payload: bytes, now: float) -> tuple[bytes | None, str | None]:
        n = SIGNATURE_TRAILER.size
        if len(payload) <= n:
            return None, "unsigned"
        body, trailer = payload[:-n], payload[-n:]
        tag, counter, sig = SIGNATURE_TRAILER.unpack(trailer)
        if tag != _TAG:
            return None, "unsigned"
        if counter == self.last_counter and sig == self._last_sig:
            return None, "repeat"
        try:
            self._pub.verify(sig, _signed_bytes(self.prefix, body, counter))
        except _exceptions.InvalidSignature:
            return None, "bad_signature"
        if counter <= self.last_counter:
            return None, "replayed"
        if abs(counter * 1e-9 - now) > self.max_age:
            return None, "stale"
        self.last_counter, self._last_sig = counter, sig
        return body, None
