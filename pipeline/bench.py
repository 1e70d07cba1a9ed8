"""What ``hhpe-bench`` (:mod:`hhpe.pipeline.cli.bench`) measures: the estimator and the stream on this machine.

- **stages**: per-stage latency (p50, p90, p99 ms) of each variant on a replay, one thread, after
  a warm-up; the stages are those of ``Estimate.latency_ms`` (``segment``, ``crops``,
  ``layerN.onnx``, ``layerN.crops``, ``pso.layerN``, ``pso``, ``total``).
- **end to end**: the stream itself (:mod:`hhpe.pipeline.stream`, as ``hhpe-stream --fast
  --preload --rerun off``, publishing on a loopback ZeroMQ port): latency from the frame's
  hand-over to ZeroMQ (p50, p90, p99), the sustained published fps, and the publish step (encode +
  send); then the headline variant once more without ``--preload``, decoding each frame as the
  producer reads it (``end_to_end_decoding``), which is what a replay of PNG files costs.
- **cold start**: a fresh ``hhpe-stream`` process to the first pose received by a subscriber,
  with an empty numba cache (``NUMBA_CACHE_DIR`` pointed at a new temporary folder) and then with
  that cache warm; **peak RSS** of the warm run's process (``getrusage``).
- **peers**, a SPEED comparison only: the inference alone of the A2J, V2V-PoseNet and
  DeepPrior++ architectures (:mod:`hhpe.models.peers`) through onnxruntime on this CPU, at their
  published input sizes, with deterministic random weights (He-scaled normal, fixed seed).
  Nothing about their accuracy is measured or implied.
- **soak** (``--soak N``): N frames through the stream (replay, looped, ``--fast``), the RSS
  after warm-up and at the end, and frames unaccounted for (in − published − dropped).

Everything uses one intra-op thread by default (the estimator is built for one core);
``--threads 1,2`` also times the peers with two.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hhpe.pipeline.measure import machine, machine_line, percentiles_ms
from hhpe.replay.errors import HhpeError

#: The stream's default variant first (the headline, the paper's full method), then its networks alone.
DEFAULT_VARIANTS = ("hybr_hier_sa", "hier_sa")
DEFAULT_SOURCE = "replay:nyu"
PEER_SEED = 2016


class BenchError(HhpeError):
    """A benchmark that cannot run (missing peer graphs, a stream process that failed)."""


# -- the estimator's stages -------------------------------------------------------------------------

GAP_MS = 1e3 / 30   # a 30 fps camera's frame period


def stage_latencies(estimator: Callable, frames: Iterable, *, warmup: int = 10,
                    gap_ms: float = 0.0) -> dict[str, list[float]]:
    """Run ``estimator`` on each frame (after ``warmup`` untimed calls on the first frames) and
    collect ``Estimate.latency_ms``: stage name → ms per frame (a stage only where it ran).
    ``gap_ms``: sleep this long before each timed frame, as between a camera's frames."""
    frames = iter(frames)
    lat: dict[str, list[float]] = {}
    head = []
    for f in frames:
        head.append(f)
        if len(head) >= warmup:
            break
    for f in head:
        estimator(f.depth_mm, f.intrinsics)
    for f in (*head, *frames):
        if gap_ms > 0:
            time.sleep(gap_ms / 1e3)
        for k, ms in estimator(f.depth_mm, f.intrinsics).latency_ms.items():
            lat.setdefault(k, []).append(ms)
    return lat


#: The three ways a frame is waited for in :func:`paced_latencies`, in the order they take turns.
PACED_MODES = ("back_to_back", "asleep", "awake")


def paced_latencies(estimator: Callable, frames: Iterable, *, gap_ms: float = GAP_MS, spin_ms: float,
                    warmup: int = 10) -> tuple[dict[str, dict[str, list[float]]], float]:
    """A camera's pace, A/B/C frame by frame: each frame is estimated either at once after the
    last (``back_to_back``), or ``gap_ms`` later with the thread asleep until then (``asleep``),
    or ``gap_ms`` later awake for the last ``spin_ms`` of it (``awake``, the stream's
    ``--spin-ms``), the three taking turns so that a busy machine weighs on each alike.
    Returns mode → ``Estimate.latency_ms`` series, and the seconds spent awake per awake frame."""
    from hhpe.pipeline.stream import stay_awake

    frames = iter(frames)
    head = [f for _, f in zip(range(warmup), frames, strict=False)]
    for f in head:   # untimed, then timed again with the rest, as stage_latencies does
        estimator(f.depth_mm, f.intrinsics)
    lat: dict[str, dict[str, list[float]]] = {m: {} for m in PACED_MODES}
    awake_s = []
    for i, f in enumerate((*head, *frames)):
        mode = PACED_MODES[i % len(PACED_MODES)]
        if mode != "back_to_back":
            due = time.perf_counter() + gap_ms / 1e3
            spin = spin_ms / 1e3 if mode == "awake" else 0.0
            s = stay_awake(due - spin, due)
            if mode == "awake":
                awake_s.append(s)
        for k, ms in estimator(f.depth_mm, f.intrinsics).latency_ms.items():
            lat[mode].setdefault(k, []).append(ms)
    return lat, float(np.mean(awake_s)) if awake_s else 0.0


def bench_paced(variant: str, *, source: str, frames: int, spin_ms: float, models: str | None = None
                ) -> dict[str, Any]:
    """:func:`paced_latencies` of ``variant``: each mode's stage percentiles, and the paced totals'
    p50 and p99 over the back-to-back ones (the ratios the stream's latency at a camera's pace is
    judged by)."""
    from hhpe.pipeline.estimator import ModelSet, create_estimator

    est = create_estimator(variant, ModelSet(models))
    lat, awake_s = paced_latencies(est, _frames(source, frames), spin_ms=spin_ms)
    out: dict[str, Any] = {"gap_ms": round(GAP_MS, 3), "spin_ms": spin_ms, "frames": frames,
                           "awake_ms_per_frame": round(awake_s * 1e3, 3),
                           **{m: {k: percentiles_ms(v) for k, v in lat[m].items()} for m in PACED_MODES}}
    base = out["back_to_back"].get("total")
    for m in ("asleep", "awake"):
        t = out[m].get("total")
        if base and t and base["p50_ms"] and base["p99_ms"]:
            out[f"{m}_ratio"] = {q: round(t[f"{q}_ms"] / base[f"{q}_ms"], 3) for q in ("p50", "p99")}
    return out


def _frames(source: str, n: int) -> Iterable:
    """``n`` frames of ``source``: a replay's read into memory first and cycled (decoding between
    two estimates would time the estimator with the caches the decoder left), a camera's next ``n``
    as they come."""
    from hhpe.replay.sources import IndexedSource, open_source

    with open_source(source) as src:
        if not isinstance(src, IndexedSource):
            yield from (f for _, f in zip(range(n), src, strict=False))
            return
        if not len(src):
            raise BenchError(f"{source}: no frames")
        held = [src[i] for i in range(min(n, len(src)))]
    for i in range(n):
        yield held[i % len(held)]


def bench_stages(variant: str, *, source: str, frames: int, models: str | None = None,
                 gap_ms: float = 0.0) -> dict[str, dict]:
    from hhpe.pipeline.estimator import ModelSet, create_estimator

    est = create_estimator(variant, ModelSet(models))
    return {k: percentiles_ms(v) for k, v in stage_latencies(est, _frames(source, frames), gap_ms=gap_ms).items()}


# -- the stream, end to end -------------------------------------------------------------------------

def run_stream_fast(variant: str, *, source: str, frames: int, models: str | None = None,
                    on_tick: Callable | None = None, tick_s: float = 0.5, preload: bool = False) -> dict[str, Any]:
    """The stream's own summary of a ``--fast --loop --rerun off [--preload]`` run of ``frames`` frames."""
    from hhpe.pipeline.stream import Stream, StreamConfig, run_stream

    config = StreamConfig(source=source, variant=variant, models=models, fast=True, loop=True, frames=frames,
                          rerun="off", zmq_bind="tcp://127.0.0.1:*", preload=preload)
    return run_stream(Stream(config), on_tick=on_tick, tick_s=tick_s)


def bench_end_to_end(variant: str, *, source: str, frames: int, models: str | None = None,
                     preload: bool = True) -> dict[str, Any]:
    s = run_stream_fast(variant, source=source, frames=frames, models=models, preload=preload)
    lat = s["latency_ms"]
    return {"source": source, "preload": preload, "frames": s["frames_in"], "published": s["published"],
            **lat["total"], "fps": s["fps"], "publish": lat.get("publish"), "estimate": lat.get("estimate"),
            "read": lat.get("read"),
            "statuses": s["statuses"], "dropped": sum(s["dropped"].values())}


# -- cold start -------------------------------------------------------------------------------------

# The child reports its own peak RSS (VmHWM) as it exits: getrusage's ru_maxrss of a child (or of
# itself) also counts the parent's pages it held between fork and exec.
_STREAM = """
import atexit, sys
def _peak():
    try:
        with open("/proc/self/status") as f:
            kb = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration, ValueError):
        return
    sys.stderr.write(f"HHPE_BENCH_PEAK_RSS_KB {kb}\\n")
atexit.register(_peak)
from hhpe.pipeline.cli.stream import stream_main
raise SystemExit(stream_main())
"""
_PEAK_LINE = "HHPE_BENCH_PEAK_RSS_KB "


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class FirstPose:
    """A fresh ``hhpe-stream`` process until its first pose: wall seconds, peak RSS (MB), the CPU
    seconds it and its children used to the end, and what it wrote on stderr."""

    seconds: float
    rss_mb: float
    cpu_s: float
    stderr: str
    pid: int


def first_pose_s(variant: str, *, source: str, frames: int, numba_cache: str | None, timeout_s: float = 600.0,
                 env: dict[str, str] | None = None) -> FirstPose:
    """A fresh ``hhpe-stream`` process, timed from its start to the first joints message a
    subscriber here receives. ``numba_cache``: the ``NUMBA_CACHE_DIR`` of the process (None: this
    process's environment); ``env``: more variables for it."""
    import zmq

    port = _free_port()
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RECONNECT_IVL, 5)   # retry fast: the publisher binds only once it is up
    sub.setsockopt(zmq.SUBSCRIBE, b"hhpe.joints")
    sub.connect(f"tcp://127.0.0.1:{port}")
    env = {**os.environ, **(env or {})}
    if numba_cache is not None:
        env["NUMBA_CACHE_DIR"] = numba_cache
    cmd = [sys.executable, "-c", _STREAM, "--source", source, "--variant", variant, "--fast",
           "--frames", str(frames), "--rerun", "off", "--zmq-bind", f"tcp://127.0.0.1:{port}",
           "--wait-subscriber", "30", "--status-every", "0"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def reap(block: bool):
        pid, status, usage = os.wait4(proc.pid, 0 if block else os.WNOHANG)
        if not pid:
            return None
        proc.returncode = os.waitstatus_to_exitcode(status)   # reaped here: Popen must not wait again
        return usage

    first = usage = None
    try:
        while first is None and usage is None and time.perf_counter() - t0 < timeout_s:
            if sub.poll(20):
                sub.recv_multipart()
                first = time.perf_counter() - t0
            else:
                usage = reap(False)
        if usage is None:
            if first is None:
                proc.kill()
            usage = reap(True)
        err = proc.stderr.read().decode(errors="replace")
    finally:
        if proc.returncode is None:
            proc.kill()
            reap(True)
        proc.stderr.close()
        sub.close()
        ctx.term()
    if first is None or proc.returncode != 0:
        raise BenchError(f"hhpe-stream {' '.join(cmd[3:])}: exit code {proc.returncode}"
                         f"{'' if first else ', nothing published'}: {err.strip()[-500:]}")
    peak = [int(line[len(_PEAK_LINE):]) for line in err.splitlines() if line.startswith(_PEAK_LINE)]
    return FirstPose(first, (peak[-1] if peak else usage.ru_maxrss) / 1024.0, usage.ru_utime + usage.ru_stime,
                     "\n".join(line for line in err.splitlines() if not line.startswith(_PEAK_LINE)), proc.pid)


def _first_run_line(err: str) -> str | None:
    return next((line for line in err.splitlines() if "first run:" in line), None)


def bench_cold_start(variant: str, *, source: str, frames: int) -> dict[str, Any]:
    """A fresh install's first start (an empty numba cache and an empty hhpe cache, so that the
    bundled clip renders too), then a warm one (both caches filled); the warm run's peak RSS. The
    kernels every process of the cold start compiled (``COMPILE_LOG_ENV``): kernel, wall and CPU s."""
    from hhpe.models._numba import COMPILE_LOG_ENV

    with tempfile.TemporaryDirectory(prefix="hhpe-cold-") as tmp:
        numba_cache, hhpe_cache, log = (str(Path(tmp) / n) for n in ("numba", "hhpe", "compiled.tsv"))
        env = {"HHPE_CACHE_DIR": hhpe_cache}
        cold = first_pose_s(variant, source=source, frames=frames, numba_cache=numba_cache,
                            env={**env, COMPILE_LOG_ENV: log})
        # A PSO variant's kernels compile on in a second process after the cold stream (its
        # first poses came from the interim variant): wait for it, timed, before the warm start.
        t = time.perf_counter()
        background_ok = _wait_background_compile({**env, "NUMBA_CACHE_DIR": numba_cache})
        background_s = time.perf_counter() - t
        warm = first_pose_s(variant, source=source, frames=frames, numba_cache=numba_cache, env=env)
        kernels = []
        if Path(log).is_file():
            for line in Path(log).read_text().splitlines():
                pid, name, wall, cpu = line.split("\t")
                kernels.append({"kernel": name, "process": "stream" if int(pid) == cold.pid else "other",
                                "wall_s": float(wall), "cpu_s": float(cpu)})
    return {"cold_s": round(cold.seconds, 3), "warm_s": round(warm.seconds, 3),
            "background_compile_s": round(background_s, 1) if background_ok else None,
            "cold_cpu_s": round(cold.cpu_s, 2), "warm_cpu_s": round(warm.cpu_s, 2),
            "stream_peak_rss_mb": round(warm.rss_mb, 1), "frames": frames, "what": (
                "cold: a fresh install (empty NUMBA_CACHE_DIR and HHPE_CACHE_DIR: every kernel compiles and the "
                "bundled clip renders); warm: the same caches, filled; cpu_s: the process and its children, "
                f"to the end of {frames} frames"),
            "cold_first_run_line": _first_run_line(cold.stderr), "warm_first_run_line": _first_run_line(warm.stderr),
            "kernels_compiled": kernels}



@contextlib.contextmanager
def _environment(**env: str):
    """This process's environment with ``env`` set, as it was again afterwards."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _wait_background_compile(env: dict[str, str], timeout_s: float = 900.0) -> bool:
    """Wait for a stream's second process (``hhpe.pipeline.warmup``) under ``env``'s caches."""
    from hhpe.pipeline.warmup import wait_compiled

    with _environment(**env):
        return wait_compiled(timeout_s)


def _process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process, from ``/proc/PID/stat``."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_cold_halves(variant: str = "hier_sa", *, source: str = "replay:nyu") -> dict[str, Any]:
    """The two halves of a fresh install's first run, each alone in its process (so a busy
    machine's CPU seconds say where the time goes): the bundled clip's renderer from an empty
    numba and hhpe cache (wall and CPU s when the clip's labels, its first frame and the whole clip
    are on disk), then ``hhpe-stream`` with an empty numba cache and the clip rendered (wall and CPU
    s to the end of its first pose). The first run's first pose waits for the longer of the
    renderer's first frame and the stream's own part. Linux only (``/proc``)."""
    from hhpe.replay import bundled

    with tempfile.TemporaryDirectory(prefix="hhpe-halves-") as tmp:
        with _environment(NUMBA_CACHE_DIR=str(Path(tmp) / "numba"), HHPE_CACHE_DIR=str(Path(tmp) / "hhpe")):
            split = Path(tmp) / "hhpe" / bundled._CLIP_DIR / "test"
            watch = {"labels": split / "joint_data.mat", "first_frame": split / "depth_1_0000001.png"}
            seen: dict[str, tuple[float, float]] = {}
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            child = bundled.start_rendering()
            if child is None:
                raise BenchError(f"{tmp}: the bundled clip did not start rendering in an empty cache")
            while child.poll() is None:
                for name, path in watch.items():
                    if name not in seen and path.exists():
                        seen[name] = (time.perf_counter() - t0, _process_cpu_s(child.pid))
                time.sleep(0.005)
            end = time.perf_counter() - t0
            usage = resource.getrusage(resource.RUSAGE_CHILDREN)
            if child.returncode != 0 or not bundled.clip_rendered():
                raise BenchError(f"python -m hhpe.replay.bundled: exit code {child.returncode}, no clip")
            seen["clip"] = (end, usage.ru_utime + usage.ru_stime - before.ru_utime - before.ru_stime)
            stream = first_pose_s(variant, source=source, frames=1, numba_cache=str(Path(tmp) / "numba-stream"))
    return {"renderer": {k: {"wall_s": round(w, 2), "cpu_s": round(c, 2)} for k, (w, c) in seen.items()},
            "stream": {"wall_s": round(stream.seconds, 2), "cpu_s": round(stream.cpu_s, 2)},
            "what": ("renderer: python -m hhpe.replay.bundled alone from empty caches, when its files appear; "
                     f"stream: hhpe-stream --variant {variant} alone to the end of its first pose, empty numba "
                     "cache, clip rendered")}

# -- peers ------------------------------------------------------------------------------------------

def peers_dir() -> Path:
    return Path(str(resources.files("hhpe.models") / "peers"))


def peer_manifest(directory: Path | None = None) -> dict:
    path = (directory or peers_dir()) / "peers.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise BenchError(f"{path}: cannot read the peer graphs' manifest ({e})") from None
    if meta.get("format") != "hhpe-peers":
        raise BenchError(f"{path}: not an hhpe peer manifest")
    return meta


def random_weights(params: Sequence[dict], seed: int = PEER_SEED) -> list[np.ndarray]:
    """Deterministic weights of the given shapes: He-scaled normal (std √(2 / fan_in)), biases 0."""
    rng = np.random.default_rng(seed)
    out = []
    for p in params:
        shape = tuple(p["shape"])
        if p["fan_in"]:
            out.append(rng.standard_normal(shape, dtype=np.float32) * np.float32(np.sqrt(2.0 / p["fan_in"])))
        else:
            out.append(np.zeros(shape, dtype=np.float32))
    return out


@dataclass
class Peer:
    name: str
    title: str
    session: Any
    input_shape: tuple[int, ...]
    output_shape: tuple[int, ...]
    parameters: int
    _keep: list   # the OrtValues the session reads its weights from

    def run(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {"input": x})[0]


def load_peer(name: str, *, threads: int = 1, directory: Path | None = None, seed: int = PEER_SEED) -> Peer:
    """An onnxruntime session of peer ``name`` with random weights as constant initializers.

    Raises:
        BenchError: an unknown peer, a graph file missing or altered (sha256), or one onnxruntime
            cannot load.
    """
    import hashlib

    import onnxruntime as ort

    directory = directory or peers_dir()
    meta = peer_manifest(directory)
    entry = meta["peers"].get(name)
    if entry is None:
        raise BenchError(f"unknown peer {name!r}; known: {', '.join(meta['peers'])}")
    path = directory / entry["file"]
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BenchError(f"{path}: cannot read the peer graph ({e.strerror})") from None
    if hashlib.sha256(data).hexdigest() != entry["sha256"]:
        raise BenchError(f"{path}: sha256 does not match peers.json; refusing to load it")
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    values = [ort.OrtValue.ortvalue_from_numpy(w) for w in random_weights(entry["weights"], seed)]
    o.add_external_initializers([p["name"] for p in entry["weights"]], values)
    try:
        s = ort.InferenceSession(data, o, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise BenchError(f"{path}: onnxruntime cannot load it ({e})") from None
    return Peer(name, entry["title"], s, tuple(entry["input"]), tuple(entry["output"]), int(entry["parameters"]),
                values)


def bench_peer(name: str, *, threads: int = 1, repeats: int = 10, warmup: int = 2) -> dict[str, Any]:
    """Inference time of one peer (ms over ``repeats`` runs after ``warmup``) on a random input."""
    peer = load_peer(name, threads=threads)
    x = np.random.default_rng(0).uniform(-1, 1, peer.input_shape).astype(np.float32)
    for _ in range(warmup):
        y = peer.run(x)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        y = peer.run(x)
        times.append((time.perf_counter() - t) * 1e3)
    if y.shape != peer.output_shape:
        raise BenchError(f"peer {name}: output {y.shape}, expected {peer.output_shape}")
    return {"title": peer.title, "threads": threads, "input": list(peer.input_shape),
            "parameters": peer.parameters, **percentiles_ms(times)}


# -- soak -------------------------------------------------------------------------------------------

def rss_mb() -> float:
    """This process's resident set now, MB (Linux /proc; the peak from getrusage elsewhere)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def soak(frames: int, *, variant: str, source: str, warmup_frames: int = 2000,
         models: str | None = None) -> dict[str, Any]:
    """``frames`` frames through the stream: RSS after ``warmup_frames`` and at the end, growth %,
    and the frames unaccounted for (frames in − published − dropped, which must be 0)."""
    samples: list[tuple[int, float]] = []

    def tick(stats) -> None:
        samples.append((stats.frames_in, rss_mb()))

    t0 = time.perf_counter()
    s = run_stream_fast(variant, source=source, frames=frames, models=models, on_tick=tick, tick_s=1.0)
    end_rss = rss_mb()
    after = [r for n, r in samples if n >= min(warmup_frames, frames // 2)]
    base = after[0] if after else end_rss
    unaccounted = s["frames_in"] - s["published"] - sum(s["dropped"].values())
    return {"frames": s["frames_in"], "published": s["published"], "dropped": s["dropped"],
            "unaccounted": unaccounted, "seconds": round(time.perf_counter() - t0, 1), "fps": s["fps"],
            "rss_after_warmup_mb": round(base, 1), "rss_end_mb": round(end_rss, 1),
            "rss_max_mb": round(max([end_rss, *(r for _, r in samples)]), 1),
            "rss_growth_pct": round(100.0 * (end_rss - base) / base, 2), "warmup_frames": warmup_frames,
            "latency_ms": {"total": s["latency_ms"]["total"]} if "total" in s["latency_ms"] else {}}


# -- everything -------------------------------------------------------------------------------------

def run_bench(*, variants: Sequence[str] = DEFAULT_VARIANTS, source: str = DEFAULT_SOURCE, frames: int = 300,
              e2e_frames: int = 1000, peers: Sequence[str] | None = None, peer_repeats: int = 10,
              threads: Sequence[int] = (1,), cold_start: bool = True, cold_frames: int = 240,
              models: str | None = None, decoding: bool = True, gap_frames: int = 150, spin_ms: float | None = None,
              log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """The whole benchmark as a JSON-ready dict (see the module docstring)."""
    out: dict[str, Any] = {"variant": variants[0], "source": source, "machine": machine(),
                           "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "variants": {}}
    from hhpe.replay.sources import IndexedSource, open_source

    with open_source(source) as src:   # a bundled clip renders on first use: not part of any timing
        preload = isinstance(src, IndexedSource)   # only a replay with random access can be preloaded
    decoding = decoding and preload
    for v in variants:
        log(f"{v}: per-stage latency over {frames} frames")
        stages = bench_stages(v, source=source, frames=frames, models=models)
        log(f"{v}: end to end over {e2e_frames} frames (hhpe-stream --fast{' --preload' if preload else ''})")
        e2e = bench_end_to_end(v, source=source, frames=e2e_frames, models=models, preload=preload)
        out["variants"][v] = {"stages": stages, "end_to_end": e2e}
        if v == variants[0] and decoding:
            log(f"{v}: end to end over {e2e_frames} frames, decoding each frame as it is read (hhpe-stream --fast)")
            out["variants"][v]["end_to_end_decoding"] = bench_end_to_end(v, source=source, frames=e2e_frames,
                                                                         models=models, preload=False)
    out["stages"] = out["variants"][variants[0]]["stages"]
    if gap_frames:
        from hhpe.pipeline.stream import DEFAULT_SPIN_MS

        spin = DEFAULT_SPIN_MS if spin_ms is None else spin_ms
        for v in variants:
            log(f"{v}: at a camera's pace, {gap_frames} frames of each of back to back, {GAP_MS:.1f} ms asleep, and "
                f"{GAP_MS:.1f} ms with the last {spin:g} ms awake, frame by frame in turn")
            out["variants"][v]["paced"] = bench_paced(v, source=source, frames=3 * gap_frames, spin_ms=spin,
                                                      models=models)
        paced = out["variants"][variants[0]]["paced"]
        # What the stream does by default (awake for --spin-ms before each frame), as before under this key.
        out["stages_with_gap"] = {"gap_ms": paced["gap_ms"], "frames": gap_frames, "variant": variants[0],
                                  "spin_ms": spin, "stages": paced["awake" if spin else "asleep"]}
    out["end_to_end"] = out["variants"][variants[0]]["end_to_end"]
    if "end_to_end_decoding" in out["variants"][variants[0]]:
        out["end_to_end_decoding"] = out["variants"][variants[0]]["end_to_end_decoding"]
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    if cold_start:
        log(f"{variants[0]}: cold and warm start (fresh processes)")
        out["cold_start_s"] = bench_cold_start(variants[0], source=source, frames=cold_frames)
        out["peak_rss_mb"] = out["cold_start_s"]["stream_peak_rss_mb"]
        out["peak_rss_of"] = f"an hhpe-stream process, {cold_frames} frames of {source}"
    else:
        out["cold_start_s"] = {}
        out["peak_rss_of"] = "this benchmark process, before the peers"
    names = list(peers) if peers is not None else list(peer_manifest()["peers"])
    out["peers"] = {}
    out["peers_note"] = ("SPEED comparison only: the published architectures through onnxruntime on this CPU "
                         "with random weights (hhpe.models.peers); no accuracy is measured or implied")
    ours = out["end_to_end"]["p50_ms"]
    for n in names:
        for t in threads:
            log(f"peer {n}: {peer_repeats} runs, {t} thread(s)")
            r = bench_peer(n, threads=t, repeats=peer_repeats)
            r["ratio_vs_ours_e2e_p50"] = round(r["p50_ms"] / ours, 1) if ours > 0 else None
            key = n if t == threads[0] else f"{n}@{t}threads"
            out["peers"][key] = r
    return out


def table_text(r: dict[str, Any]) -> str:
    """The results of :func:`run_bench` as the command prints them."""
    lines: list[str] = []
    lines.append(f"machine: {machine_line(r['machine'])}")
    for v, res in r["variants"].items():
        lines.append(f"\n{v}: per-stage latency, ms ({r['source']}, one thread)")
        lines.append(f"  {'stage':<16}{'p50':>8}{'p90':>8}{'p99':>8}")
        for k, p in res["stages"].items():
            lines.append(f"  {k:<16}{p['p50_ms']:8.3f}{p['p90_ms']:8.3f}{p['p99_ms']:8.3f}")
        for run in ("end_to_end", "end_to_end_decoding"):
            e = res.get(run)
            if not e:
                continue
            how = "--fast --preload" if e.get("preload") else "--fast, decoding each frame as it is read"
            lines.append(f"  end to end (hhpe-stream {how}, {e['published']} frames): p50 {e['p50_ms']:.2f}  "
                         f"p90 {e['p90_ms']:.2f}  p99 {e['p99_ms']:.2f} ms, {e['fps']} fps sustained")
            for key, what in (("estimate", "the estimator inside the stream"), ("read", "reading a frame (producer)"),
                              ("publish", "publish (encode + ZeroMQ send)")):
                if e.get(key):
                    lines.append(f"    {what}: p50 {e[key]['p50_ms']:.3f}  p99 {e[key]['p99_ms']:.3f} ms")
    paced = {v: res["paced"] for v, res in r["variants"].items() if res.get("paced")}
    if paced:
        g = next(iter(paced.values()))
        lines.append(f"\nat a camera's pace ({g['gap_ms']:.1f} ms before each frame), the estimator's total, ms; the "
                     f"three take turns frame by frame ({g['frames'] // 3} frames each):")
        lines.append(f"  {'variant':<14}{'back to back p50/p99':>22}{'asleep p50/p99 (x)':>30}"
                     f"{'awake last ' + format(g['spin_ms'], 'g') + ' ms p50/p99 (x)':>38}")
        for v, g in paced.items():
            b, a, w = (g[m]["total"] for m in PACED_MODES)
            ra, rw = g.get("asleep_ratio", {}), g.get("awake_ratio", {})
            lines.append(f"  {v:<14}{b['p50_ms']:>12.2f} /{b['p99_ms']:>7.2f}"
                         f"{a['p50_ms']:>12.2f} /{a['p99_ms']:>7.2f} "
                         f"({ra.get('p50', 0):.2f}/{ra.get('p99', 0):.2f})"
                         f"{w['p50_ms']:>14.2f} /{w['p99_ms']:>7.2f} "
                         f"({rw.get('p50', 0):.2f}/{rw.get('p99', 0):.2f})")
        lines.append(f"  awake costs {g['awake_ms_per_frame']:.2f} ms of one core per frame "
                     f"({100 * g['awake_ms_per_frame'] / g['gap_ms']:.1f} % at 30 fps)")
    c = r.get("cold_start_s") or {}
    if c:
        lines.append(f"\ncold start to the first published pose: {c['cold_s']:.2f} s for a fresh install (empty "
                     f"numba and hhpe caches; {c['cold_cpu_s']:.1f} CPU s), {c['warm_s']:.2f} s warm "
                     f"({c['warm_cpu_s']:.1f} CPU s)")
        if c.get("cold_first_run_line"):
            lines.append(f"  it said: {c['cold_first_run_line']}")
        if c.get("background_compile_s") is not None:
            lines.append(f"  its second process went on compiling the PSO's kernels for "
                         f"{c['background_compile_s']:.1f} s after the cold stream ended")
        ks = c.get("kernels_compiled") or []
        if ks:
            lines.append(f"  {len(ks)} kernels compiled, {sum(k['cpu_s'] for k in ks):.1f} CPU s in all:")
            for k in ks:
                lines.append(f"    {k['kernel']:<48}{k['process']:>10}{k['wall_s']:8.2f} s{k['cpu_s']:8.2f} CPU s")
    lines.append(f"peak RSS: {r['peak_rss_mb']:.1f} MB ({r['peak_rss_of']})")
    if r["peers"]:
        ours = r["end_to_end"]["p50_ms"]
        lines.append(f"\npeers — {r['peers_note']}")
        lines.append(f"  {'architecture':<46}{'threads':>8}{'p50 ms':>10}{'p90 ms':>10}   ours ({r['variant']}, "
                     f"end to end p50 {ours:.2f} ms) is")
        for p in r["peers"].values():
            # From the p50s themselves: the rounded ratio is 0.0 for a peer over 20x faster than ours.
            factor = p["p50_ms"] / ours if ours > 0 else None   # how many times ours is faster
            than = "n/a" if not factor else f"{factor:.1f}× faster" if factor >= 1 else f"{1 / factor:.1f}× slower"
            lines.append(f"  {p['title']:<46}{p['threads']:>8}{p['p50_ms']:10.2f}{p['p90_ms']:10.2f}   {than}")
    return "\n".join(lines)

