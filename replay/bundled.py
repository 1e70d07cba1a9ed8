"""The built-in default: a clip in NYU's exact on-disk layout, rendered by our renderer.

``replay:nyu`` with no dataset on disk plays it. It is rendered deterministically on first use
into a user cache and reused after that; it needs no network. One process renders it at a time
(an exclusive lock on ``nyu-clip-vN.lock`` beside it): its labels first, then its frames in
order, each file whole, and last ``hhpe-clip.json``, which says the clip is complete. A process
that opens the clip while another renders it follows the rendering (:class:`FollowedClip`): a
first ``hhpe-stream`` starts on the clip's first frames instead of waiting for all of them
(docs/benchmarks.md, "Cold start").
Cache: ``$HHPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/hhpe``, else ``~/.cache/hhpe``.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hhpe.replay.errors import DatasetNotFoundError
from hhpe.replay.frame import Frame
from hhpe.replay.native import check_index
from hhpe.replay.nyu import JOINT_FILE, NyuSource, nyu_depth_name

#: Bump when the renderer's output changes, so caches of an older clip are not reused.
CLIP_VERSION = 4
CLIP_FRAMES = 240
CLIP_SEED = 2016
CLIP_PRESET = "nyu"
CLIP_KEYFRAME_EVERY = 24
_CLIP_DIR = f"nyu-clip-v{CLIP_VERSION}"
_MARKER = "hhpe-clip.json"
#: How often a follower looks for the next frame file, s (a frame takes the renderer ~10-30 ms).
_POLL_S = 0.003


def cache_root() -> Path:
    """Where hhpe keeps what it renders for itself."""
    if os.environ.get("HHPE_CACHE_DIR"):
        return Path(os.environ["HHPE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hhpe"


#: A child renderer's first frames, at its parent's priority; then it yields the CPU (``_yield_cpu``).
_URGENT_FRAMES = 3
_LATER_NICE = 10


def _yield_cpu() -> None:
    """Lower every thread of this process by ``_LATER_NICE`` (Linux keeps a nice value per thread;
    threads made later inherit it): the stream that follows the clip is still compiling its
    kernels, and the frames after the first are not wanted before it is done."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + _LATER_NICE, 19))
        except OSError:
            pass


def _render_clip(root: Path, *, for_follower: bool = False, after_urgent: Callable[[], None] | None = None) -> None:
    """Render the clip into ``root`` (empty or missing): labels, frames, then the marker.
    ``for_follower``: a child of a first run, which yields the CPU after its first frames, once
    it has called ``after_urgent`` (the follower's own work, at its priority)."""
    from hhpe.replay.nyu import write_nyu_split
    from hhpe.replay.synthetic import open_synthetic

    src = open_synthetic(CLIP_PRESET, seed=CLIP_SEED, frames=CLIP_FRAMES, mode="sequence",
                         keyframe_every=CLIP_KEYFRAME_EVERY)
    # Every label before any frame (no rendering needed): a follower can open the clip at once.
    joints = np.stack([src.joints_mm(i) for i in range(CLIP_FRAMES)])

    def frames():
        for i in range(CLIP_FRAMES):
            if for_follower and i == _URGENT_FRAMES:
                if after_urgent is not None:
                    after_urgent()
                _yield_cpu()
            yield src.read(i).depth_mm

    write_nyu_split(root, "test", frames(), joints, src.intrinsics, writers=os.cpu_count() or 1)
    part = root / f".{_MARKER}.part"
    part.write_text(json.dumps({
        "what": "hhpe's bundled synthetic clip in NYU layout (view 1, test split)",
        "version": CLIP_VERSION, "preset": CLIP_PRESET, "seed": CLIP_SEED, "frames": CLIP_FRAMES,
        "keyframe_every": CLIP_KEYFRAME_EVERY,
    }, indent=2) + "\n")
    os.replace(part, root / _MARKER)


def _clip_dir() -> Path:
    return cache_root() / _CLIP_DIR


def _lock_path() -> Path:
    return cache_root() / f"{_CLIP_DIR}.lock"


def render_log() -> Path:
    """Where a child renderer (``start_rendering``) writes its stderr, appended."""
    return cache_root() / f"{_CLIP_DIR}.log"


def clip_rendered() -> bool:
    """Whether the bundled clip is in the cache already (a look at one file)."""
    return (_clip_dir() / _MARKER).is_file()


def _open_lock() -> int:
    path = _lock_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)


def _try_lock(fd: int, kind: int) -> bool:
    try:
        fcntl.flock(fd, kind | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def rendering_elsewhere() -> bool:
    """Whether a process renders the clip now (holds its lock)."""
    fd = _open_lock()
    try:
        return not _try_lock(fd, fcntl.LOCK_SH)
    finally:
        os.close(fd)   # (and with it the shared lock, if taken)


def start_rendering(after_urgent: str | None = None) -> subprocess.Popen | None:
    """Render the bundled clip into the cache in a child process (``python -m hhpe.replay.bundled``),
    so that a first run compiles its estimator meanwhile and then follows the rendering; None when
    the clip is rendered already or another process renders it. The child holds the lock from
    before it starts (this process takes it and hands it over), so an ``open_source`` made right
    after this call follows it. The caller waits for the child.

    ``after_urgent``: ``"hhpe.module:function"``, a function of no arguments the child calls after
    its first frames, before it yields the CPU (the stream's first run: kernels the stream wants
    later, compiled in the child meanwhile). What it raises is written to the child's stderr
    (:func:`render_log`, as everything the child writes there) and the rendering goes on."""
    if after_urgent is not None and not (after_urgent.startswith("hhpe.") and ":" in after_urgent):
        raise ValueError(f"after_urgent {after_urgent!r}: not an 'hhpe.module:function' name")
    if clip_rendered():
        return None
    fd = _open_lock()
    try:
        if not _try_lock(fd, fcntl.LOCK_EX):
            return None
        hook = [] if after_urgent is None else [after_urgent]
        with open(render_log(), "ab") as err:
            return subprocess.Popen([sys.executable, "-m", "hhpe.replay.bundled", str(fd), *hook], pass_fds=(fd,),
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    finally:
        os.close(fd)   # the child's copy keeps the lock


def nyu_clip_root(*, lock_fd: int | None = None, after_urgent: Callable[[], None] | None = None) -> Path:
    """Root of the bundled clip (``<root>/test/`` in NYU layout), rendering it if needed.

    Safe against concurrent first uses: the renderer holds the clip's lock (``lock_fd``: one it
    was handed, already locked; else this call waits for it), and what a renderer that was killed
    left is rendered again. The clip is deterministic, so a follower of an earlier attempt reads
    the same bytes from this one.
    """
    final = _clip_dir()
    if clip_rendered():
        if lock_fd is not None:
            os.close(lock_fd)
        return final
    fd = _open_lock() if lock_fd is None else lock_fd
    try:
        if lock_fd is None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        if not clip_rendered():   # (another process may have finished it while this one waited)
            shutil.rmtree(final, ignore_errors=True)
            try:
                _render_clip(final, for_follower=lock_fd is not None, after_urgent=after_urgent)
            except BaseException:
                shutil.rmtree(final, ignore_errors=True)
                raise
    finally:
        os.close(fd)
    return final


class FollowedClip(NyuSource):
    """The bundled clip while another process renders it: its labels are there first, its frames
    come in order, each file whole (``write_nyu_split``); a frame not written yet is waited for.
    A renderer that stops before the labels (a crash as it starts): this process renders the clip
    itself, and raises what went wrong. One that stops later (interrupted, killed): reading a
    frame it did not write raises DatasetNotFoundError naming the frame, as ``close()`` does
    during a wait; the next run renders the clip again."""

    def __init__(self, root: Path) -> None:
        self._closed = threading.Event()
        self._complete = False
        self._wait_for(root / "test" / JOINT_FILE, render_if_stopped=True)
        super().__init__(root, "test", 1)

    def _check_pngs(self, mat_path: Path) -> None:
        if clip_rendered():   # complete already: the whole clip's check (else its frames are coming)
            self._complete = True
            super()._check_pngs(mat_path)

    def _wait_for(self, path: Path, *, render_if_stopped: bool = False) -> None:
        """Until ``path`` exists, or the clip is complete (then a missing file is the reader's error)."""
        while not self._complete and not path.exists():
            if clip_rendered():
                self._complete = True
            elif not rendering_elsewhere():
                if not render_if_stopped:
                    raise DatasetNotFoundError(path, "hhpe's bundled clip's renderer stopped before writing it")
                nyu_clip_root()
            elif self._closed.wait(_POLL_S):
                raise DatasetNotFoundError(path, "closed while hhpe's bundled clip was rendering")

    def read(self, index: int) -> Frame:
        if not self._complete:
            self._wait_for(self.split_dir / nyu_depth_name(self.view, check_index(self.name, index, len(self))))
        return super().read(index)

    def close(self) -> None:
        self._closed.set()
        super().close()


def open_clip() -> NyuSource:
    """The bundled clip's source: read from the cache, followed while another process renders it,
    or rendered here first."""
    if not clip_rendered() and rendering_elsewhere():
        return FollowedClip(_clip_dir())
    return NyuSource(nyu_clip_root(), "test", 1)


def _hook(name: str) -> Callable[[], None]:
    """start_rendering's ``after_urgent``, resolved; what it raises is told, not raised."""
    def call() -> None:
        import importlib

        module, _, function = name.partition(":")
        try:
            getattr(importlib.import_module(module), function)()
        except Exception as e:   # the clip matters more: the stream does without the hook's work
            sys.stderr.write(f"hhpe.replay.bundled: {name} failed ({type(e).__name__}: {e}); rendering on\n")
    return call


if __name__ == "__main__":   # start_rendering's child: argv[1] is the lock it was handed, argv[2] a hook
    nyu_clip_root(lock_fd=int(sys.argv[1]), after_urgent=_hook(sys.argv[2]) if len(sys.argv) > 2 else None)
