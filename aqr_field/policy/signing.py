"""Ed25519 keys and signatures for policy packages (``cryptography``).

A package's signature covers the exact bytes of its ``manifest.json``; the manifest in
turn pins every other member by SHA-256, so one signature vouches for the whole package.
Keys are PEM (PKCS#8 private, SubjectPublicKeyInfo public) as ``aqr-fly keygen`` writes
them; OpenSSH ``ssh-ed25519`` keys (``ssh-keygen -t ed25519``) are accepted as well.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from aqr_field.errors import PackageError
from aqr_field.policy.archive import read_limited

__all__ = [
    "SIGNATURE_BYTES",
    "fingerprint",
    "generate_keypair",
    "load_private_key",
    "load_public_key",
    "sign",
    "verify",
]

SIGNATURE_BYTES = 64
_MAX_KEY_FILE_BYTES = 16 * 1024


def generate_keypair(out: str | os.PathLike) -> tuple[Path, Path]:
    """Write a new private key to ``out`` (mode 0600) and its public key to ``out.pub``.

    Refuses to overwrite either file: losing a signing key silently is worse than an error.
    """
    private_path = Path(out)
    public_path = private_path.with_name(private_path.name + ".pub")
    for path in (private_path, public_path):
        if path.exists():
            raise PackageError(f"{path}: already exists; refusing to overwrite a key")
    if not private_path.parent.is_dir():
        raise PackageError(f"{private_path.parent}: folder does not exist")
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    public_pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    # O_EXCL: never clobber a key that appeared since the check; 0600 from the first byte
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(private_pem)
    try:
        fd = os.open(public_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        private_path.unlink()
        raise PackageError(f"{public_path}: already exists; refusing to overwrite a key") from None
    with os.fdopen(fd, "wb") as fh:
        fh.write(public_pem)
    return private_path, public_path


def _read_key_file(path: str | os.PathLike) -> bytes:
    return read_limited(path, _MAX_KEY_FILE_BYTES, f"key {path}", PackageError)


def load_private_key(path: str | os.PathLike) -> Ed25519PrivateKey:
    """An unencrypted Ed25519 private key, PEM or OpenSSH."""
    data = _read_key_file(path)
    loaders = (
        serialization.load_pem_private_key,
        serialization.load_ssh_private_key,
    )
    for loader in loaders:
        try:
            key = loader(data, password=None)
        except (ValueError, TypeError, UnicodeError):
            continue
        if not isinstance(key, Ed25519PrivateKey):
            raise PackageError(f"{path}: not an Ed25519 key ({type(key).__name__})")
        return key
    raise PackageError(f"{path}: not an unencrypted Ed25519 private key (PEM or OpenSSH)")


def load_public_key(source: str | os.PathLike | bytes | Ed25519PublicKey) -> Ed25519PublicKey:
    """An Ed25519 public key from a key object, a file path, or PEM / OpenSSH bytes."""
    if isinstance(source, Ed25519PublicKey):
        return source
    label = "public key" if isinstance(source, bytes) else str(source)
    data = source if isinstance(source, bytes) else _read_key_file(source)
    for loader in (serialization.load_pem_public_key, serialization.load_ssh_public_key):
        try:
            key = loader(data)
        except (ValueError, TypeError, UnicodeError, UnsupportedAlgorithm):
            continue
        if not isinstance(key, Ed25519PublicKey):
            raise PackageError(f"{label}: not an Ed25519 key ({type(key).__name__})")
        return key
    if b"PRIVATE KEY" in data:
        raise PackageError(f"{label}: this is a private key; pass the .pub file")
    raise PackageError(f"{label}: not an Ed25519 public key (PEM or OpenSSH)")


def fingerprint(key: Ed25519PublicKey | Ed25519PrivateKey) -> str:
    """SHA-256 of the raw 32-byte public key, hex; names the signer in a manifest."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def sign(message: bytes, key: Ed25519PrivateKey) -> bytes:
    return key.sign(message)


def verify(message: bytes, signature: bytes, key: Ed25519PublicKey) -> bool:
    if len(signature) != SIGNATURE_BYTES:
        return False
    try:
        key.verify(signature, message)
    except InvalidSignature:
        return False
    return True
