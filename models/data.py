"""Training data for the cascades: rendered frames, localised and cropped as at run time.

Each chunk is a folder of ``.npy`` files (no pickle) with, per frame:

- ``image``   (N, S, S) uint8   the normalised cube crop, ``(x + 1) / 2 · 255`` (255 = background)
- ``fine``    (N, 2S, 2S) uint8  the same cube at twice the resolution (the finger layers' finest level)
- ``centre``  (N, 3) float32    the *detected* hand centre, mm, camera frame
- ``camera``  (N, 4) float32    fx, fy, cx, cy of the frame
- ``joints``  (N, 21, 3) float32 ground truth in crop coordinates (see hhpe.pipeline.segment)
- ``joints_mm`` (N, 21, 3) float32 ground truth, mm, camera frame
- ``located`` (N,) bool          whether the runtime localiser found a hand (outside the classic
                                 domain: the hand, its centre within ``LOCATED_MM`` of a true joint,
                                 not a distractor or the body)

Chunks are written atomically (a temporary folder renamed into place), so an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hhpe.pipeline.segment import DEFAULT_LOCATE, HandLocator

CROP_SIZE = 64
FINE_SIZE = 2 * CROP_SIZE
#: Outside the classic domain a frame counts as located only when the localiser's centre lies this
#: near a true joint: scenes with distractors at the hand's depth make it take another blob, and a
#: crop of that teaches the networks nothing.
LOCATED_MM = 100.0
FIELDS = ("image", "fine", "centre", "camera", "joints", "joints_mm", "located")


@dataclass(frozen=True)
class ChunkSpec:
    """Frames [start, start + count) of
    ``synthetic:<preset>?seed=<seed>&mode=iid&hand=<hand>&emitter=<emitter>&domain=<domain>``.

    ``hand_scale`` is the classic domain's range of global scales; another ``domain``
    (``hhpe.replay.domain``: ``wide``) draws the whole hand, its scale included, and ignores it."""

    preset: str
    seed: int
    start: int
    count: int
    hand_scale: tuple[float, float] = (1.0, 1.0)
    hand: str = "right"
    emitter: str = "both"
    domain: str = "classic"

    @property
    def name(self) -> str:
        # The classic domain's chunks keep the names they always had (work folders reuse them).
        domain = "" if self.domain == "classic" else f"-{self.domain}"
        return f"{self.preset}-s{self.seed}-{self.start:07d}-{self.count}-{self.hand}-{self.emitter}{domain}"


def encode_image(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint((x + 1.0) * 127.5), 0, 255).astype(np.uint8)


def decode_image(q: np.ndarray) -> np.ndarray:
    return q.astype(np.float32) * (2.0 / 255.0) - 1.0


def chunk_source(spec: ChunkSpec):
    """The synthetic source whose frames [spec.start, spec.start + spec.count) the chunk holds."""
    from dataclasses import replace

    from hhpe.replay.synthetic import PRESETS, SyntheticSource

    config = replace(PRESETS[spec.preset], hand_scale=spec.hand_scale)
    return SyntheticSource(config, seed=spec.seed, frames=spec.start + spec.count, mode="iid", hand=spec.hand,
                           emitter=spec.emitter, domain=spec.domain)


def render_chunk(spec: ChunkSpec, out_dir: Path) -> Path:
    """Render, localise and crop one chunk into ``out_dir/spec.name`` (skipped if it exists with
    every field; a chunk from before the ``fine`` crops is rendered again)."""
    final = out_dir / spec.name
    if _complete(final):
        return final
    src = chunk_source(spec)
    loc = HandLocator(DEFAULT_LOCATE, size=CROP_SIZE)
    n = spec.count
    data = {
        "image": np.full((n, CROP_SIZE, CROP_SIZE), 255, np.uint8),
        "fine": np.full((n, FINE_SIZE, FINE_SIZE), 255, np.uint8),
        "centre": np.zeros((n, 3), np.float32),
        "camera": np.zeros((n, 4), np.float32),
        "joints": np.zeros((n, 21, 3), np.float32),
        "joints_mm": np.zeros((n, 21, 3), np.float32),
        "located": np.zeros(n, bool),
    }
    buf = np.empty((CROP_SIZE, CROP_SIZE), np.float32)
    fine = np.empty((FINE_SIZE, FINE_SIZE), np.float32)
    other_blob = 0
    for k in range(n):
        f = src.read(spec.start + k)
        K = f.intrinsics
        data["camera"][k] = (K.fx, K.fy, K.cx, K.cy)
        data["joints_mm"][k] = f.joints_mm
        loc.reset()  # independent frames: no tracking from one to the next
        centre = loc.locate(f.depth_mm, K)
        if centre is None:
            continue
        if spec.domain != "classic" and np.linalg.norm(f.joints_mm - centre, axis=1).min() > LOCATED_MM:
            other_blob += 1
            continue
        crop = loc.crop(f.depth_mm, K, centre, out=buf, fine=fine)
        data["image"][k] = encode_image(crop.image)
        data["fine"][k] = encode_image(crop.fine)
        data["centre"][k] = centre
        data["joints"][k] = crop.to_crop(f.joints_mm)
        data["located"][k] = True
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{spec.name}-", dir=out_dir))
    for key, value in data.items():
        np.save(tmp / f"{key}.npy", value, allow_pickle=False)
    done = {**asdict(spec), "located": int(data["located"].sum())}
    if spec.domain != "classic":
        done["other_blob"] = other_blob   # frames whose located blob was not the hand
    (tmp / "done.json").write_text(json.dumps(done) + "\n")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def _complete(chunk: Path) -> bool:
    return (chunk / "done.json").is_file() and all((chunk / f"{k}.npy").is_file() for k in FIELDS)


def render_chunks(specs: list[ChunkSpec], out_dir: Path, *, workers: int = 2, progress=None) -> list[Path]:
    """Render every chunk (in ``workers`` processes), skipping those already done."""
    todo = [s for s in specs if not _complete(out_dir / s.name)]
    done = [out_dir / s.name for s in specs if s not in todo]
    if progress:
        progress(len(done), len(specs))
    if todo:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for path in pool.map(render_chunk, todo, [out_dir] * len(todo)):
                done.append(path)
                if progress:
                    progress(len(done), len(specs))
    return sorted(done)


@dataclass
class Dataset:
    """Chunks concatenated in memory."""

    image: np.ndarray
    fine: np.ndarray
    centre: np.ndarray
    camera: np.ndarray
    joints: np.ndarray
    joints_mm: np.ndarray
    located: np.ndarray

    @classmethod
    def load(cls, paths: list[Path], *, located_only: bool = True) -> Dataset:
        parts = {k: [] for k in FIELDS}
        for p in paths:
            for k in FIELDS:
                parts[k].append(np.load(p / f"{k}.npy", allow_pickle=False))
        d = cls(**{k: np.concatenate(v) for k, v in parts.items()})
        return d.subset(d.located) if located_only else d

    def subset(self, sel: np.ndarray) -> Dataset:
        return Dataset(**{k: getattr(self, k)[sel] for k in FIELDS})

    def __len__(self) -> int:
        return len(self.image)


__all__ = ["CROP_SIZE", "FINE_SIZE", "ChunkSpec", "Dataset", "chunk_source", "decode_image", "encode_image",
           "render_chunk", "render_chunks"]
