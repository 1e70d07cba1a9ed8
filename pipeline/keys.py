"""CURVE key pairs for the ZeroMQ stream (the command: ``hhpe-keys``, :mod:`hhpe.pipeline.cli.keys`).

    hhpe-keys --out keys/server        # keys/server.key (secret, mode 0600) and keys/server.pub

Both files hold one Z85 line (40 characters, ``zmq.curve_keypair``). The publisher reads the
secret key (``ZmqPublisher(bind, curve_secret_key="keys/server.key")``); clients need only the
public one (``subscribe(endpoint, server_key="keys/server.pub")``), and make an ephemeral key
pair of their own.
"""

from __future__ import annotations

import os
from pathlib import Path

from hhpe.replay.errors import HhpeError, SettingError

Z85_KEY_LENGTH = 40
SECRET_SUFFIX = ".key"
PUBLIC_SUFFIX = ".pub"


class CurveKeyError(HhpeError):
    """A key file that cannot be written or read, or does not hold a Z85 CURVE key."""


class KeyExistsError(CurveKeyError, SettingError):
    """A key file that exists, which only ``force`` overwrites."""

    def __init__(self, path: Path) -> None:
        SettingError.__init__(self, "force", f"{path}: exists; refusing to overwrite a key without {{setting}}")


def write_keypair(stem: str | Path, *, force: bool = False) -> tuple[Path, Path]:
    """Make a CURVE key pair and write ``STEM.key`` (secret, mode 0600) and ``STEM.pub``.

    Raises:
        KeyExistsError: a file exists (without ``force``).
        CurveKeyError: a file cannot be written.
    """
    import zmq

    stem = Path(stem)
    secret, public = stem.with_name(stem.name + SECRET_SUFFIX), stem.with_name(stem.name + PUBLIC_SUFFIX)
    if not force:
        for path in (secret, public):
            if path.exists():
                raise KeyExistsError(path)
    if not stem.parent.is_dir():
        raise CurveKeyError(f"{stem.parent}: no such directory")
    pub, sec = zmq.curve_keypair()
    try:
        if force and secret.exists():
            secret.unlink()
        # Created 0600 from the start: the secret is never readable by others, not even briefly.
        fd = os.open(secret, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(sec.decode("ascii") + "\n")
        os.chmod(secret, 0o600)   # whatever the umask did
        public.write_text(pub.decode("ascii") + "\n")
    except OSError as e:
        raise CurveKeyError(f"{e.filename or stem}: cannot write the key ({e.strerror})") from None
    return secret, public


def read_key(key: str | bytes | Path) -> bytes:
    """A Z85 CURVE key from a key file's path, or the 40-character key itself.

    Raises:
        CurveKeyError: no such file, or not a 40-character Z85 key.
    """
    if isinstance(key, bytes):
        text = key.decode("ascii", errors="replace").strip()
        where = "key"
    elif isinstance(key, str) and len(key) == Z85_KEY_LENGTH and not Path(key).exists():
        text, where = key, "key"
    else:
        path = Path(key)
        try:
            text = path.read_text(encoding="ascii", errors="replace").strip()
        except OSError as e:
            raise CurveKeyError(f"{path}: cannot read the key ({e.strerror})") from None
        where = str(path)
    from zmq.utils import z85

    if len(text) != Z85_KEY_LENGTH:
        raise CurveKeyError(f"{where}: not a Z85 CURVE key (expected {Z85_KEY_LENGTH} characters, got {len(text)})")
    try:
        z85.decode(text.encode("ascii"))
    except (ValueError, KeyError, UnicodeEncodeError):
        raise CurveKeyError(f"{where}: not a Z85 CURVE key (characters outside Z85)") from None
    return text.encode("ascii")
