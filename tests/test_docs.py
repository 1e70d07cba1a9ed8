"""The documentation: a README short enough to read, links that lead somewhere, the commands CI
runs, and the README's Python client run against a real ``hhpe-stream``."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from processes import finish

from hhpe.pipeline.wire import STATUSES
from hhpe.pipeline.zmq_sink import DEFAULT_ENDPOINT

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
MAX_README_LINES = 250
STREAM = "import sys; from hhpe.pipeline.cli.stream import stream_main; sys.exit(stream_main(sys.argv[1:]))"
FENCE = re.compile(r"^```.*?^```[ \t]*$", re.M | re.S)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code spans (where brackets are not links)."""
    return re.sub(r"`[^`\n]*`", "", FENCE.sub("", text))


def _anchors(path: Path) -> set[str]:
    """GitHub's anchors of the headings of a Markdown file (lower case, punctuation dropped,
    spaces to hyphens; repeats get -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        if m := re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line):
            slug = re.sub(r"[^\w\- ]", "", m.group(1).lower()).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_the_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines (at most {MAX_README_LINES})"


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_points_at_a_file_that_exists(doc):
    targets = LINK.findall(_prose(doc.read_text(encoding="utf-8")))
    broken = []
    for target in targets:
        if re.match(r"[a-z][a-z0-9+.-]*:", target):      # http:, https:, mailto: ...
            continue
        path, _, anchor = target.partition("#")
        file = (doc.parent / path).resolve() if path else doc
        if not file.is_file():
            broken.append(f"{target}: no file {file}")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            broken.append(f"{target}: no heading #{anchor} in {file.name}")
    assert not broken, f"{doc.name}: " + "; ".join(broken)


def test_the_docs_have_links_to_check():
    # The link test above passes vacuously on a file without links: the README links every doc.
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in LINK.findall(_prose(README.read_text()))}
    assert {d.resolve() for d in DOCS} <= linked, sorted(str(d) for d in DOCS if d.resolve() not in linked)


def test_the_readme_holds_the_commands_that_ci_and_the_stream_test_run():
    lines = [line.strip() for line in README.read_text(encoding="utf-8").splitlines()]
    ci = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    test_command = ("python3 -m venv .venv && . .venv/bin/activate && pip install '.[test]' && ruff check . "
                    "&& python -m pytest")
    assert ci[-1] == test_command and test_command in lines   # .ci/run runs the README's second command
    # tests/test_stream.py runs the first (hhpe-stream --source replay:nyu, cut short).
    assert ("python3 -m venv .venv && . .venv/bin/activate && pip install . && hhpe-stream --source replay:nyu"
            in lines)


def test_every_recipe_the_docs_name_exists():
    named = set()
    for doc in [README, *DOCS]:
        named |= set(re.findall(r"models/recipes/[\w.-]+\.toml", doc.read_text(encoding="utf-8")))
    assert named, "the docs name no recipe"
    assert all((REPO / n).is_file() for n in named), sorted(n for n in named if not (REPO / n).is_file())


def _readme_client() -> str:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Quick start 3"):]
    return re.search(r"^```python\n(.*?)^```", section, re.M | re.S).group(1)


@pytest.mark.subprocess
def test_the_readme_client_reads_a_real_stream(tmp_path):
    """The README's ten-line client, as written (only the endpoint changed), subscribed to a real
    ``hhpe-stream`` of the bundled clip: it prints every frame's sequence number, status and
    hand, and a wrist where a hand held at arm's length is."""
    client = _readme_client()
    assert len(client.strip().splitlines()) <= 14 and DEFAULT_ENDPOINT in client
    folder = Path(tempfile.mkdtemp(prefix="hhpe-", dir="/tmp"))   # ipc paths: at most 107 characters
    endpoint = f"ipc://{folder / 's'}"
    (tmp_path / "client.py").write_text(client.replace(DEFAULT_ENDPOINT, endpoint))
    env = {**{k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")},
           "PYTHONUNBUFFERED": "1", "DEPTHAI_LEVEL": "error"}
    frames = 12
    reader = subprocess.Popen([sys.executable, str(tmp_path / "client.py")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env)
    try:
        # --fast: nothing is dropped however busy the machine (paced, a late frame is superseded).
        stream = subprocess.Popen([sys.executable, "-c", STREAM, "--source", "replay:nyu", "--frames", str(frames),
                                   "--fast", "--rerun", "off", "--zmq-bind", endpoint, "--wait-subscriber", "60"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        rc, out, err = finish(stream, timeout_s=300)
        assert rc == 0, err
        assert f"frames in {frames} = published {frames}" in out, out
    finally:
        reader.kill()
        printed, client_err = reader.communicate(timeout=30)
        for p in folder.iterdir():
            p.unlink()
        folder.rmdir()
    rows = [line.split(maxsplit=5) for line in printed.splitlines()]
    assert len(rows) == frames, (printed, client_err)
    assert [int(r[0]) for r in rows] == list(range(frames))
    assert all(r[1] in STATUSES and r[2] == "right" and r[4] == "ms" and float(r[3]) > 0 for r in rows), printed
    wrists = np.array([[float(x) for x in r[5].strip("[]").split()] for r in rows if r[1] in ("ok", "degraded")])
    assert len(wrists) >= frames // 2, printed
    # The bundled clip's hand is 300-900 mm from the camera (the renderer's range): so is its wrist, give or take.
    assert np.all((wrists[:, 2] > 200) & (wrists[:, 2] < 1100)), wrists
