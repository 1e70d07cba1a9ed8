"""The built-in default: a clip in NYU's exact on-disk layout, rendered by our renderer.

``replay:nyu`` with no dataset on disk plays it. It is rendered deterministically on first use
(about two seconds) into a user cache and reused after that; it needs no network.
Cache: ``$HHPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/hhpe``, else ``~/.cache/hhpe``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

#: Bump when the renderer's output changes, so caches of an older clip are not reused.
CLIP_VERSION = 4
CLIP_FRAMES = 240
CLIP_SEED = 2016
CLIP_PRESET = "nyu"
CLIP_KEYFRAME_EVERY = 24
_CLIP_DIR = f"nyu-clip-v{CLIP_VERSION}"


def cache_root() -> Path:
    """Where hhpe keeps what it renders for itself."""
    if os.environ.get("HHPE_CACHE_DIR"):
        return Path(os.environ["HHPE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hhpe"


def _render_clip(root: Path) -> None:
    from hhpe.replay.nyu import write_nyu_split
    from hhpe.replay.synthetic import open_synthetic

    src = open_synthetic(CLIP_PRESET, seed=CLIP_SEED, frames=CLIP_FRAMES, mode="sequence",
                         keyframe_every=CLIP_KEYFRAME_EVERY)
    joints = np.empty((CLIP_FRAMES, 21, 3))

    def depth_frames():
        for i in range(CLIP_FRAMES):
            frame = src.read(i)
            joints[i] = frame.joints_mm
            yield frame.depth_mm

    # write_nyu_split consumes the frames before it writes the labels, so joints are complete.
    write_nyu_split(root, "test", depth_frames(), joints, src.intrinsics)
    (root / "hhpe-clip.json").write_text(json.dumps({
        "what": "hhpe's bundled synthetic clip in NYU layout (view 1, test split)",
        "version": CLIP_VERSION, "preset": CLIP_PRESET, "seed": CLIP_SEED, "frames": CLIP_FRAMES,
        "keyframe_every": CLIP_KEYFRAME_EVERY,
    }, indent=2) + "\n")


def nyu_clip_root() -> Path:
    """Root of the bundled clip (``<root>/test/`` in NYU layout), rendering it if needed.

    Safe against concurrent first uses: each renders into its own temporary folder and the
    first to finish renames it into place.
    """
    final = cache_root() / _CLIP_DIR
    if (final / "hhpe-clip.json").is_file():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{_CLIP_DIR}-", dir=final.parent))
    try:
        _render_clip(tmp)
        try:
            os.replace(tmp, final)
        except OSError:
            if not (final / "hhpe-clip.json").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final
