"""Per-cell credentials: a certificate authority and one certificate per node (mutual TLS).

A multi-process cell runs its zenoh bus over TLS on loopback: the supervisor's router and
every node process authenticate each other with certificates signed by the cell's own CA,
and the router's access control knows each peer by its certificate's common name (the node
name: `arm`, `controller`, …), so the command keys accept puts only from the nodes allowed to
send them (vfd_hal.runtime.acl). `vfd keys init` writes the files; private keys are created
with mode 0600 and the folder with 0700.

Layout of a key folder (default `~/.local/share/vfd/keys/<cell>`, or `$VFD_KEYS_DIR/<cell>`)::

    ca.pem                   the cell's CA certificate (public)
    ca.key                   its private key (0600): only `vfd keys` needs it
    <name>.pem, <name>.key   one pair per identity (0600 for the key)

Identities: the node names, `supervisor`, and `operator` (tools such as `vfd echo`,
`vfd view`, `vfd bridge`: they may read every stream and press the e-stop).

Certificates: ECDSA P-256, SHA-256, valid 10 years, subject CN = the identity, SAN
localhost / 127.0.0.1 / ::1 (zenoh's TLS link checks the server name when connecting);
made with the `cryptography` package (pyca).
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from vfd_hal.errors import VfdError

IDENTITIES = ("supervisor", "operator", "ft", "camera", "laser", "arm", "detector",
              "controller", "plant", "sim")
VALID_DAYS = 3650


class KeysError(VfdError):
    """Credentials are missing, unreadable or have unsafe permissions."""


@dataclass(frozen=True)
class Credential:
    """The files one identity presents on the cell's bus."""

    name: str
    ca: Path
    cert: Path
    key: Path


def default_dir(cell: str) -> Path:
    root = os.environ.get("VFD_KEYS_DIR")
    base = Path(root) if root else Path.home() / ".local" / "share" / "vfd" / "keys"
    return base / cell


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # also when the file existed with other bits


def init_keys(directory: Path, cell: str, names: tuple[str, ...] = IDENTITIES,
              force: bool = False, hosts: tuple[str, ...] = ()) -> list[Path]:
    """Create the cell's CA and a certificate per identity; returns the files written.

    Existing files are kept unless `force` (then everything is re-issued: old certificates
    stop working). `hosts`: more names or addresses the certificates are valid for (the
    supervisor's listen address on another host: zenoh's TLS checks it when connecting)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    written: list[Path] = []
    now = _dt.datetime.now(_dt.UTC)
    pem = serialization.Encoding.PEM

    def key_bytes(k) -> bytes:
        return k.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_cert_path, ca_key_path = directory / "ca.pem", directory / "ca.key"
    if force or not (ca_cert_path.exists() and ca_key_path.exists()):
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"vfd {cell} CA")])
        ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
              .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
              .not_valid_before(now - _dt.timedelta(minutes=5))
              .not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                           crl_sign=True, content_commitment=False,
                                           key_encipherment=False, data_encipherment=False,
                                           key_agreement=False, encipher_only=False,
                                           decipher_only=False), critical=True)
              .sign(ca_key, hashes.SHA256()))
        _write_private(ca_key_path, key_bytes(ca_key))
        ca_cert_path.write_bytes(ca.public_bytes(pem))
        written += [ca_cert_path, ca_key_path]
        force = True  # a new CA re-issues every certificate
    else:
        ca = x509.load_pem_x509_certificate(ca_cert_path.read_bytes())
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
    san = x509.SubjectAlternativeName([_san(h) for h in ("localhost", "127.0.0.1", "::1",
                                                          *hosts)])
    for ident in names:
        cert_path, key_path = directory / f"{ident}.pem", directory / f"{ident}.key"
        if not force and cert_path.exists() and key_path.exists():
            continue
        k = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ident)]))
                .issuer_name(ca.subject).public_key(k.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - _dt.timedelta(minutes=5))
                .not_valid_after(now + _dt.timedelta(days=VALID_DAYS))
                .add_extension(san, critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(key_path, key_bytes(k))
        cert_path.write_bytes(cert.public_bytes(pem))
        written += [cert_path, key_path]
    return written


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def ensure_server_name(directory: Path, cell: str, host: str) -> bool:
    """Make the supervisor's certificate valid for `host` (re-issued if it is not);
    True if it was re-issued."""
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((directory / "supervisor.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    have = {str(n.value) for n in names}
    if host in have:
        return False
    extra = tuple(sorted(have - {"localhost", "127.0.0.1", "::1"})) + (host,)
    (directory / "supervisor.pem").unlink()
    init_keys(directory, cell, ("supervisor",), hosts=extra)
    return True


def credential(directory: Path, name: str) -> Credential:
    """The files of identity `name`; KeysError if missing or readable by others."""
    c = Credential(name, directory / "ca.pem", directory / f"{name}.pem",
                   directory / f"{name}.key")
    for p in (c.ca, c.cert, c.key):
        if not p.is_file():
            raise KeysError(f"missing credential file {p}: create the cell's keys with "
                            f"`vfd keys init --dir {directory}`")
    mode = c.key.stat().st_mode & 0o777
    if mode & 0o077:
        raise KeysError(f"{c.key} is readable by others (mode {mode:o}): "
                        f"chmod 600 {c.key}")
    return c


def ensure_keys(directory: Path, cell: str) -> bool:
    """Create the credentials if the folder has none; True if it created them."""
    if (directory / "ca.pem").exists():
        missing = [n for n in IDENTITIES if not (directory / f"{n}.pem").exists()]
        if missing:
            init_keys(directory, cell, tuple(missing))
        return False
    init_keys(directory, cell)
    return True
