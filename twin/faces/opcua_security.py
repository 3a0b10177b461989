"""Who the OPC UA server says it is and who may talk to it: its identity (ApplicationUri,
BuildInfo), its certificate (made on first start and kept, or given), the security policies of
its endpoints, and the login (one user and password; anonymous sessions read-only).

Policies: Basic256Sha256 Sign and SignAndEncrypt always; None only on a loopback endpoint or
with ``allow_none``. The certificate is self-signed, made with asyncua's certificate helpers
(``asyncua.crypto.cert_gen``) into ``cert_dir`` on the first start and loaded on the next ones
(made again only when it has expired or was made for another ApplicationUri).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import ipaddress
import os
import socket
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from urllib.parse import urlparse

from asyncua import ua
from asyncua.crypto import cert_gen
from asyncua.crypto.permission_rules import SimpleRoleRuleset, User, UserRole
from asyncua.server.user_managers import UserManager
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

import twin

APPLICATION_URI = "urn:a-axis-twin:server"
PRODUCT_URI = "urn:a-axis-twin"
PRODUCT_NAME = "A-axis digital twin"
MANUFACTURER = "a-axis-twin project"
CERT_NAME, KEY_NAME = "server-cert.der", "server-key.pem"
CERT_DAYS = 5 * 365           # days a certificate made here is valid
SECURE = (ua.SecurityPolicyType.Basic256Sha256_Sign,
          ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)


class SecurityError(ValueError):
    """A certificate or key that cannot be used: (option, why)."""

    def __init__(self, option: str, why: str):
        super().__init__(f"{option}: {why}")
        self.option, self.why = option, why


def is_loopback(endpoint: str) -> bool:
    """True when the endpoint's host is a loopback address (names other than localhost: no)."""
    try:
        host = urlparse(endpoint).hostname or ""
    except ValueError:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def policies(endpoint: str, allow_none: bool = False) -> list:
    """The security policies offered: Basic256Sha256 Sign and SignAndEncrypt, and None on a
    loopback endpoint or when allowed."""
    none = [ua.SecurityPolicyType.NoSecurity] if allow_none or is_loopback(endpoint) else []
    return none + list(SECURE)


@dataclass
class Security:
    """Where the server's certificate is: ``cert``/``key`` files given, else ``cert_dir``
    (made there on the first start). ``allow_none``: offer policy None on any address."""
    cert_dir: Path = Path("runs") / "opcua-pki"
    cert: Path | None = None
    key: Path | None = None
    allow_none: bool = False


@dataclass
class Identity:
    """The certificate and key the server loads, and the ApplicationUri they name."""
    cert: Path
    key: Path
    application_uri: str
    made: bool                  # made on this start (a client must trust it anew)

    @property
    def thumbprint(self) -> str:
        """SHA-1 of the DER certificate (hex), how OPC UA clients name a certificate."""
        return hashlib.sha1(self.cert.read_bytes()).hexdigest()


def _certificate(path: Path, option: str) -> x509.Certificate:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SecurityError(option, f"cannot read {path} ({e.strerror})") from None
    for load in (x509.load_der_x509_certificate, x509.load_pem_x509_certificate):
        with contextlib.suppress(ValueError):
            return load(data)
    raise SecurityError(option, f"{path} is not a DER or PEM X.509 certificate")


def _uri_of(cert: x509.Certificate) -> str | None:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        return None
    uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else None


def _write_private(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` through a temporary file (created 0600) and a rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _names(endpoint: str) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(APPLICATION_URI)]
    for dns in dict.fromkeys((socket.gethostname(), "localhost")):
        names.append(x509.DNSName(dns))
    try:
        host = urlparse(endpoint).hostname or ""
    except ValueError:
        host = ""
    for ip in dict.fromkeys(("127.0.0.1", "::1", host)):
        with contextlib.suppress(ValueError):
            names.append(x509.IPAddress(ipaddress.ip_address(ip)))
    return names


def _usable(cert: x509.Certificate) -> bool:
    now = datetime.now(timezone.utc)
    return (cert.not_valid_before_utc <= now <= cert.not_valid_after_utc
            and _uri_of(cert) == APPLICATION_URI)


def identity(sec: Security, endpoint: str) -> Identity:
    """The certificate and key to load: the files given (checked), else those kept in
    ``sec.cert_dir``, made there when missing, expired or made for another ApplicationUri."""
    if (sec.cert is None) != (sec.key is None):
        raise SecurityError("--cert" if sec.key is None else "--key",
                            "--cert and --key go together")
    if sec.cert is not None:
        cert = _certificate(sec.cert, "--cert")
        try:
            _key_of(sec.key)
        except (OSError, ValueError, TypeError) as e:
            raise SecurityError("--key", f"{sec.key}: not a usable private key "
                                f"({getattr(e, 'strerror', None) or e})") from None
        uri = _uri_of(cert)
        if uri is None:
            raise SecurityError("--cert", f"{sec.cert} names no ApplicationUri (a URI in its "
                                "subjectAltName)")
        return Identity(sec.cert, sec.key, uri, made=False)
    d = sec.cert_dir
    cert_path, key_path = d / CERT_NAME, d / KEY_NAME
    try:
        d.mkdir(parents=True, exist_ok=True)
        if key_path.is_file() and cert_path.is_file():
            with contextlib.suppress(SecurityError):
                if _usable(_certificate(cert_path, "--cert-dir")):
                    _key_of(key_path)
                    return Identity(cert_path, key_path, APPLICATION_URI, made=False)
        key = cert_gen.generate_private_key()
        cert = cert_gen.generate_self_signed_app_certificate(
            key, PRODUCT_NAME, {"organizationName": MANUFACTURER}, _names(endpoint),
            extended=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
            days=CERT_DAYS)
        _write_private(key_path, cert_gen.dump_private_key_as_pem(key), 0o600)
        _write_private(cert_path, cert.public_bytes(Encoding.DER), 0o644)
    except OSError as e:
        raise SecurityError("--cert-dir", f"cannot keep the certificate in {d} "
                            f"({e.strerror or e})") from None
    return Identity(cert_path, key_path, APPLICATION_URI, made=True)


def _key_of(path: Path):
    from cryptography.hazmat.primitives.serialization import (load_der_private_key,
                                                              load_pem_private_key)
    data = Path(path).read_bytes()
    try:
        return load_pem_private_key(data, password=None)
    except ValueError:
        return load_der_private_key(data, password=None)


# -- authentication ----------------------------------------------------------------------------
@dataclass
class Auth:
    user: str
    password: str


class PasswordUsers(UserManager):
    """One user name and password; anonymous sessions become read-only (UserRole.Anonymous)."""

    def __init__(self, name: str, password: str):
        self._name = name.encode()
        self._password = password.encode()

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username is None:       # an anonymous (or certificate) token: read-only
            return User(role=UserRole.Anonymous)
        ok_name = hmac.compare_digest(str(username or "").encode(), self._name)
        pw = password if isinstance(password, bytes) else str(password or "").encode()
        ok_pw = hmac.compare_digest(pw, self._password)
        return User(role=UserRole.User, name=username) if ok_name and ok_pw else None


class NoAnonymousCalls(SimpleRoleRuleset):
    """asyncua's role ruleset, with anonymous sessions allowed everything but Call (their
    writes are refused item by item, with BadUserAccessDenied, by the write gate)."""

    def __init__(self):
        super().__init__()
        denied = {ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)}
        self._permission_dict[UserRole.Anonymous] = self._permission_dict[UserRole.User] - denied


async def secure(server, endpoint: str, ident: Identity, sec: Security,
                 auth: Auth | None) -> None:
    """Give an initialised asyncua Server its identity, certificate, policies and login."""
    server.set_server_name(PRODUCT_NAME)
    server.product_uri = PRODUCT_URI
    server.manufacturer_name = MANUFACTURER
    await server.set_application_uri(ident.application_uri)
    built = datetime.fromtimestamp(Path(twin.__file__).stat().st_mtime, timezone.utc)
    await server.set_build_info(PRODUCT_URI, MANUFACTURER, PRODUCT_NAME, twin.__version__,
                                twin.__version__, built)
    await server.load_certificate(str(ident.cert))
    await server.load_private_key(str(ident.key))
    offered = policies(endpoint, sec.allow_none)
    if auth:
        server.set_security_policy(offered, permission_ruleset=NoAnonymousCalls())
        server.set_identity_tokens([ua.AnonymousIdentityToken, ua.UserNameIdentityToken])
    else:
        server.set_security_policy(offered)
        server.set_identity_tokens([ua.AnonymousIdentityToken])
