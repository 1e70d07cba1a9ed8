"""``python -m hhpe.models.peers [--out DIR]``: write the peer architectures' ONNX graphs
(:mod:`hhpe.models.peers`; needs the train extra, onnx)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hhpe.models import peers


def main(argv: list[str] | None = None) -> int:
    """``python -m hhpe.models.peers [--out DIR]``."""
    p = argparse.ArgumentParser(prog="python -m hhpe.models.peers", description=(
        "Write the ONNX graphs (weights external, never written) of the peer architectures that "
        "hhpe-bench times."))
    p.add_argument("--out", default=str(Path(peers.__file__).parent / "peers"))
    args = p.parse_args(argv)
    meta = peers.write_peers(Path(args.out))
    for name, m in meta["peers"].items():
        print(f"{name}: {m['title']}, {m['parameters'] / 1e6:.2f} M parameters, "
              f"{(Path(args.out) / m['file']).stat().st_size / 1024:.0f} KB")
    return 0
