"""The built-in default: a clip in NYU's exact on-disk layout, rendered by our renderer.

``replay:nyu`` with no dataset on disk plays it. It is rendered deterministically on first use
(about two seconds) into a user cache and reused after that; it needs no network.
Cache: ``$HHPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/hhpe``, else ``~/.cache/hhpe``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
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
    write_nyu_split(root, "test", depth_frames(), joints, src.intrinsics, writers=os.cpu_count() or 1)
    (root / "hhpe-clip.json").write_text(json.dumps({
        "what": "hhpe's bundled synthetic clip in NYU layout (view 1, test split)",
        "version": CLIP_VERSION, "preset": CLIP_PRESET, "seed": CLIP_SEED, "frames": CLIP_FRAMES,
        "keyframe_every": CLIP_KEYFRAME_EVERY,
    }, indent=2) + "\n")


def _clip_dir() -> Path:
    return cache_root() / _CLIP_DIR


def clip_rendered() -> bool:
    """Whether the bundled clip is in the cache already (a look at one file)."""
    return (_clip_dir() / "hhpe-clip.json").is_file()


def start_rendering() -> subprocess.Popen | None:
    """Render the bundled clip into the cache in a child process (``python -m hhpe.replay.bundled``),
    so that a first run compiles its estimator meanwhile; None when it is rendered already. The
    caller waits for the process; :func:`nyu_clip_root` then finds the clip (or, had the child
    failed, renders it itself and raises what went wrong)."""
    if clip_rendered():
        return None
    return subprocess.Popen([sys.executable, "-m", "hhpe.replay.bundled"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def nyu_clip_root() -> Path:
    """Root of the bundled clip (``<root>/test/`` in NYU layout), rendering it if needed.

    Safe against concurrent first uses: each renders into its own temporary folder and the
    first to finish renames it into place.
    """
    final = _clip_dir()
    if clip_rendered():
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


if __name__ == "__main__":   # start_rendering's child
    nyu_clip_root()
