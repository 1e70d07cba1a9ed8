"""``hhpe-keys --out STEM``: a CURVE key pair for the ZeroMQ stream (:mod:`hhpe.pipeline.keys`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hhpe.pipeline.cli import run_cli
from hhpe.pipeline.keys import write_keypair


def keys_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-keys --out STEM``: write a CURVE key pair for the ZeroMQ stream."""
    p = argparse.ArgumentParser(prog="hhpe-keys", description=(
        "Write a ZeroMQ CURVE key pair: STEM.key (the publisher's secret key, mode 0600) and STEM.pub "
        "(its public key, for clients). Each file is one Z85 line."))
    p.add_argument("--out", default="hhpe-server", metavar="STEM", help="file name stem (default hhpe-server)")
    p.add_argument("--force", action="store_true", help="overwrite existing key files")

    def main(args: argparse.Namespace) -> int:
        secret, public = write_keypair(args.out, force=args.force)
        print(f"secret key: {secret} (mode 0600; give it to the publisher only)")
        print(f"public key: {public} (give it to clients): {public.read_text().strip()}")
        return 0

    return run_cli(main, p, argv)


if __name__ == "__main__":
    sys.exit(keys_main())
