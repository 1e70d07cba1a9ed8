"""The commands of :mod:`hhpe.replay`: ``python -m hhpe.replay.domain_pictures`` (the pictures
of the renderer's sensor families beside real frames). The library modules hold no argparse."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hhpe.replay import domain_pictures
from hhpe.replay.domain_pictures import depth_panel, family_picture
from hhpe.replay.errors import DatasetFormatError


def domain_pictures_main(argv: list[str] | None = None) -> int:
    """``python -m hhpe.replay.domain_pictures DIR [--real PNG ...]``."""
    import cv2

    from hhpe.replay import domain as D

    p = argparse.ArgumentParser(prog="python -m hhpe.replay.domain_pictures", description=(
        domain_pictures.__doc__.split("\n\n")[0]))
    p.add_argument("out", type=Path)
    p.add_argument("--real", type=Path, default=None, help="a 16-bit depth PNG to draw the same way")
    p.add_argument("--unit-mm", type=float, default=1.0, help="the PNG's depth unit")
    p.add_argument("--fx", type=float, default=476.007)
    p.add_argument("--centre", default=None, metavar="U,V,Z", help="the hand's centre (px, px, mm) in --real")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for family in D.SENSOR_FAMILIES:
        cv2.imwrite(str(args.out / f"sensor-{family}.png"), family_picture(family))
    if args.real is not None:
        if args.centre is None:
            p.error("--real needs --centre U,V,Z")
        raw = cv2.imread(str(args.real), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise DatasetFormatError(f"{args.real}: not a 16-bit one-channel PNG")
        depth = np.rint(raw.astype(np.float64) * args.unit_mm).astype(np.uint16)
        u, v, z = (float(x) for x in args.centre.split(","))
        name = f"real-{args.real.parent.name}-{args.real.stem}.png"
        title = f"real ({args.real.parent.name}/{args.real.name})"
        cv2.imwrite(str(args.out / name), depth_panel(depth, args.fx, (u, v, z), title))
    return 0
