"""hhpe-bench: the JSON it writes, the peer graphs it times, a fresh process's first pose. No timing asserts."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import tomllib
from fnmatch import fnmatch
from pathlib import Path

import numpy as np
import pytest

from hhpe.pipeline.bench import BenchError, first_pose_s, load_peer, peer_manifest, peers_dir, random_weights

ROOT = Path(__file__).resolve().parent.parent
PEER_OUTPUTS = {"a2j": (1, 14, 3), "v2v": (1, 14, 44, 44, 44), "deepprior": (1, 14, 3)}
PEER_INPUTS = {"a2j": (1, 1, 176, 176), "v2v": (1, 1, 88, 88, 88), "deepprior": (1, 1, 128, 128)}


@pytest.mark.slow
def test_peer_graphs_are_small_load_and_give_the_documented_shapes():
    meta = peer_manifest()
    assert set(meta["peers"]) == set(PEER_OUTPUTS)
    for name, entry in meta["peers"].items():
        assert (peers_dir() / entry["file"]).stat().st_size < 100_000, name   # no weights in the file
        peer = load_peer(name)
        assert peer.input_shape == PEER_INPUTS[name]
        assert [i.shape for i in peer.session.get_inputs()] == [list(PEER_INPUTS[name])]
        y = peer.run(np.random.default_rng(1).uniform(-1, 1, peer.input_shape).astype(np.float32))
        assert y.shape == PEER_OUTPUTS[name] and y.dtype == np.float32
        assert np.all(np.isfinite(y)), name
        assert peer.session.get_providers() == ["CPUExecutionProvider"]
    assert meta["peers"]["a2j"]["parameters"] > 23_000_000       # a ResNet-50 backbone and three heads


def test_random_weights_are_deterministic_and_he_scaled():
    params = [{"name": "w", "shape": [256, 128, 3, 3], "fan_in": 128 * 9}, {"name": "b", "shape": [256], "fan_in": 0}]
    a, b = random_weights(params), random_weights(params)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert a[0].dtype == np.float32 and abs(a[0].std() - np.sqrt(2 / (128 * 9))) < 1e-3
    assert not a[1].any()


def test_an_altered_peer_graph_is_refused(tmp_path):
    for f in peers_dir().iterdir():
        shutil.copy(f, tmp_path / f.name)
    data = bytearray((tmp_path / "deepprior.onnx").read_bytes())
    data[-1] ^= 0xFF
    (tmp_path / "deepprior.onnx").write_bytes(bytes(data))
    with pytest.raises(BenchError, match="sha256"):
        load_peer("deepprior", directory=tmp_path)
    with pytest.raises(BenchError, match="unknown peer"):
        load_peer("resnet", directory=tmp_path)


def test_peer_graphs_are_package_data():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["hhpe.models"]
    for f in (ROOT / "models" / "peers").iterdir():
        assert any(fnmatch(f"peers/{f.name}", p) for p in patterns), f.name


@pytest.mark.subprocess
def test_short_bench_writes_the_documented_json_without_torch_or_onnx(tmp_path):
    out = tmp_path / "bench.json"
    # torch and onnx made unimportable: the benchmark must run on a plain install.
    code = ("import sys; sys.modules['torch'] = None; sys.modules['onnx'] = None; "
            "from hhpe.pipeline.cli.bench import bench_main; raise SystemExit(bench_main(sys.argv[1:]))")
    p = subprocess.run([sys.executable, "-c", code, "--frames", "3", "--e2e-frames", "12", "--peers", "deepprior",
                        "--peer-repeats", "1", "--gap-frames", "3", "--no-cold-start", "--quiet", "--json", str(out)],
                       capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["variant"] == "hybr_hier_sa" and set(r["variants"]) == {"hybr_hier_sa", "hier_sa"}   # the default first
    for v, stages in ((v, r["variants"][v]["stages"]) for v in r["variants"]):
        assert {"segment", "crops", "layer0.onnx", "layer3.onnx", "total"} <= set(stages), v
        for p_ in stages.values():
            assert {"p50_ms", "p90_ms", "p99_ms"} <= set(p_) and p_["p50_ms"] <= p_["p99_ms"]
    assert {"pso", "pso.layer0", "pso.layer3", "layer1.crops"} <= set(r["variants"]["hybr_hier_sa"]["stages"])
    e = r["end_to_end"]
    assert {"p50_ms", "p99_ms", "fps"} <= set(e) and e["published"] == 12 and e["fps"] > 0
    assert e["publish"]["p50_ms"] >= 0 and e["preload"] is True
    g = r["stages_with_gap"]
    assert g["gap_ms"] == pytest.approx(1e3 / 30, abs=1e-3) and g["frames"] == 3 and "total" in g["stages"]
    for v in r["variants"]:   # at a camera's pace, three ways in turn, side by side with back to back
        paced = r["variants"][v]["paced"]
        assert all(paced[m]["total"]["n"] == 3 for m in ("back_to_back", "asleep", "awake")), v
        assert paced["spin_ms"] == g["spin_ms"] > 0 and set(paced["awake_ratio"]) == {"p50", "p99"}
    assert "back to back p50/p99" in p.stdout and "awake last" in p.stdout
    d = r["end_to_end_decoding"]          # the same stream decoding each frame as it is read
    assert d["preload"] is False and d["published"] == 12 and d["read"]["p50_ms"] > 0
    assert r["peers"]["deepprior"]["p50_ms"] > 0 and r["peers"]["deepprior"]["ratio_vs_ours_e2e_p50"] > 0
    assert isinstance(r["cold_start_s"], dict) and isinstance(r["peak_rss_mb"], float)
    assert r["machine"]["cores"] >= 1 and r["machine"]["cpu"]
    isa = r["machine"]["isa"]   # what INT8 speed depends on, from /proc/cpuinfo (None where there is none)
    assert isa is None or set(isa) == {"avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8"}
    assert isa is None or any(ln.startswith("machine:") and "VNNI" in ln for ln in p.stdout.splitlines())
    assert "SPEED comparison only" in p.stdout
    # "ours is F× faster" (or "1/F× slower") than the peer, F = the peer's p50 / ours end to end
    ours, peer = e["p50_ms"], r["peers"]["deepprior"]
    factor = peer["p50_ms"] / ours
    line = next(ln for ln in p.stdout.splitlines() if ln.strip().startswith(peer["title"]))
    assert line.rstrip().endswith(f"{factor:.1f}× faster" if factor >= 1 else f"{1 / factor:.1f}× slower"), line
    assert peer["ratio_vs_ours_e2e_p50"] == round(factor, 1)


def _peak_rss_mb(code: str) -> float:
    """The peak RSS (VmHWM) of a fresh process that runs ``code``, as it reports it: a child's
    ru_maxrss would also count this process's pages held between fork and exec."""
    report = "print(next(ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM:')))"
    out = subprocess.run([sys.executable, "-c", f"{code}\n{report}"], capture_output=True, text=True, timeout=120,
                         check=True)
    return int(out.stdout.split()[-1]) / 1024.0


@pytest.mark.subprocess
def test_a_fresh_stream_process_publishes_its_first_pose():
    # What the stream must import before it can publish anything, in a process that does only that.
    bare_mb = _peak_rss_mb("import cv2, numpy, onnxruntime, zmq")
    t0 = time.perf_counter()
    first = first_pose_s("hier_sa", source="replay:nyu", frames=3, numba_cache=None)
    # timed from the process's start to the first message, both inside this call
    assert 0 < first.seconds < time.perf_counter() - t0 and first.cpu_s > 0
    # the stream holds those libraries and, besides them, its networks, frames and numba's code
    assert first.rss_mb > bare_mb


@pytest.mark.subprocess
@pytest.mark.slow
def test_a_first_run_says_once_that_it_compiles_and_a_warm_one_says_nothing(tmp_path):
    """An empty numba cache: one line says what compiles and that it is a one-time cost, and the
    compile log lists the kernels; the same cache again: no such line, nothing compiled."""
    from hhpe.models._numba import COMPILE_LOG_ENV

    log = tmp_path / "compiled.tsv"
    cold = first_pose_s("hier_sa", source="replay:nyu", frames=3, numba_cache=str(tmp_path / "numba"),
                        env={COMPILE_LOG_ENV: str(log)})
    told = [line for line in cold.stderr.splitlines() if "first run:" in line]
    assert len(told) == 1 and "compiling the numba kernels of hier_sa" in told[0] and "one-time" in told[0], told
    kernels = {line.split("\t")[1] for line in log.read_text().splitlines()}
    assert {"hhpe.pipeline.segment._blobs", "hhpe.pipeline.attention.attend"} <= kernels
    assert not any(k.startswith("hhpe.pipeline.pso") for k in kernels)   # Hier_SA has no PSO to compile
    log.unlink()
    warm = first_pose_s("hier_sa", source="replay:nyu", frames=3, numba_cache=str(tmp_path / "numba"),
                        env={COMPILE_LOG_ENV: str(log)})
    assert "first run:" not in warm.stderr and not log.exists()


def test_bench_option_errors_are_one_line(tmp_path):
    from hhpe.pipeline.cli.bench import bench_main

    assert bench_main(["--frames", "0", "--quiet"]) == 2
    assert bench_main(["--json", str(tmp_path / "no" / "such" / "x.json"), "--quiet"]) == 2


@pytest.mark.slow
def test_a_short_soak_accounts_for_every_frame(tmp_path, capsys):
    from hhpe.pipeline.cli.bench import bench_main

    out = tmp_path / "soak.json"
    assert bench_main(["--soak", "60", "--soak-warmup", "20", "--variants", "hier_sa", "--quiet",
                       "--json", str(out)]) == 0
    s = json.loads(out.read_text())["soak"]
    assert s["frames"] == 60 and s["unaccounted"] == 0 and s["published"] + sum(s["dropped"].values()) == 60
    assert s["rss_end_mb"] > 0 and s["rss_after_warmup_mb"] > 0 and "rss_growth_pct" in s
    assert "unaccounted 0" in capsys.readouterr().out


@pytest.mark.slow
def test_bench_estimator_times_stages_back_to_back_or_with_a_cameras_gaps(tmp_path, capsys):
    from hhpe.pipeline.cli.bench import estimator_main as bench_estimator_main

    out = tmp_path / "est.json"
    assert bench_estimator_main(["--source", "replay:nyu", "--variants", "hier_sa", "--gap-ms", "2",
                                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["gap_ms"] == 2.0 and r["results"]["hier_sa"]["total"]["n"] == 240
    assert "layer3.onnx" in r["results"]["hier_sa"] and "hier_sa:" in capsys.readouterr().out
    assert bench_estimator_main(["--source", "replay:nyu", "--gap-ms", "-1"]) == 2
    assert "--gap-ms must be between 0 and 10000" in capsys.readouterr().err


# -- the command: hhpe-bench, its subcommands, and their old names ------------------------------------

#: Each subcommand and a flag it took under its old name (hhpe-bench-NAME).
SUBCOMMAND_FLAGS = {"estimator": "--gap-ms", "stream": "--zmq-bind", "sources": "--nyu"}


def test_hhpe_bench_lists_its_subcommands(capsys):
    from hhpe.pipeline.cli.bench import bench_main

    with pytest.raises(SystemExit) as e:
        bench_main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and out.startswith("usage: hhpe-bench [-h]")
    assert "--soak" in out   # the full run's options stay at the top
    for name in SUBCOMMAND_FLAGS:
        assert f"'hhpe-bench {name}'" in " ".join(out.split()), name


@pytest.mark.parametrize("name", sorted(SUBCOMMAND_FLAGS))
def test_each_subcommand_has_its_help_with_its_old_flags(name, capsys):
    from hhpe.pipeline.cli.bench import bench_main

    with pytest.raises(SystemExit) as e:
        bench_main([name, "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and out.startswith(f"usage: hhpe-bench {name} [-h]"), out[:80]
    assert SUBCOMMAND_FLAGS[name] in out and "--soak" not in out


def test_hhpe_bench_sources_runs_under_its_new_name(tmp_path, capsys):
    from hhpe.pipeline.cli.bench import bench_main

    out = tmp_path / "sources.json"
    assert bench_main(["sources", "--frames", "2", "--json", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    results = json.loads(out.read_text())["results"]
    assert printed[0].split()[:2] == ["what", "frames/s"] and printed[-1].startswith("machine: ")
    assert len(printed) == len(results) + 2   # a row per measurement
    assert {"render synthetic:nyu (sequence)", "read replay:nyu (bundled clip, NYU format)"} <= set(results)
    for what, r in results.items():
        # 2 frames in the best of 3 repeats: frames/s and ms/frame are the same time, inverted.
        assert r["frames"] == 2 and r["fps"] > 0, what
        assert r["fps"] * r["ms_per_frame"] == pytest.approx(1000, rel=0.01), what
        assert r["p50_ms"] <= r["p90_ms"], what


def test_an_old_name_warns_once_and_runs_the_subcommand_under_that_name(capsys):
    from hhpe.pipeline.cli.bench import bench_estimator_alias, bench_main

    assert bench_estimator_alias(["--source", "replay:nyu", "--gap-ms", "-1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["hhpe-bench-estimator: deprecated, and gone in the next release: type 'hhpe-bench estimator' "
                   "instead (the same options)",
                   "hhpe-bench-estimator: error: --gap-ms must be between 0 and 10000, got -1.0"]
    assert bench_main(["estimator", "--source", "replay:nyu", "--gap-ms", "-1"]) == 2   # the new name: no warning
    assert capsys.readouterr().err.splitlines() == [
        "hhpe-bench estimator: error: --gap-ms must be between 0 and 10000, got -1.0"]


@pytest.mark.subprocess
@pytest.mark.parametrize("name", sorted(SUBCOMMAND_FLAGS))
def test_the_old_console_scripts_are_installed_and_warn(name):
    old = shutil.which(f"hhpe-bench-{name}", path=str(Path(sys.executable).parent))
    assert old is not None, f"hhpe-bench-{name} is not installed next to {sys.executable} (pip install -e .)"
    p = subprocess.run([old, "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.startswith(f"usage: hhpe-bench-{name} [-h]"), p.stderr
    assert SUBCOMMAND_FLAGS[name] in p.stdout
    assert p.stderr.splitlines() == [f"hhpe-bench-{name}: deprecated, and gone in the next release: type "
                                     f"'hhpe-bench {name}' instead (the same options)"]
