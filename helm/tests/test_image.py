"""The container image, as far as it can be checked without a Docker engine.

The Dockerfile is read statically: a non-root numeric user, the server as entrypoint, the
two ports, and every `GRASP_*` variable it sets is a flag the server has. Then the server
binary (`GRASP_SERVER_BIN`) is run the way the image and the chart run it: as UID/GID 65532,
with the root filesystem read-only (a private mount namespace with `/` remounted
read-only), and must serve `/live`, `/ready` and `/metrics`.
"""

from __future__ import annotations

import os
import re
import selectors
import shutil
import signal
import subprocess
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
CONFIG_RS = ROOT / "server" / "src" / "config.rs"
#: The image's user, and the chart's `runAsUser`.
UID = 65532


def instructions() -> list[tuple[str, str]]:
    """`(INSTRUCTION, arguments)` of the final stage, continuation lines joined."""
    text = DOCKERFILE.read_text().replace("\\\n", " ")
    lines = [l.strip() for l in text.splitlines() if l.strip() and not l.strip().startswith("#")]
    stages: list[list[tuple[str, str]]] = []
    for line in lines:
        word, _, rest = line.partition(" ")
        if word.upper() == "FROM":
            stages.append([])
        stages[-1].append((word.upper(), rest.strip()))
    assert len(stages) >= 2, "a multi-stage build"
    return stages[-1]


def test_the_final_stage_runs_the_server_as_a_numeric_non_root_user():
    final = instructions()
    users = [a for w, a in final if w == "USER"]
    assert users, "no USER in the final stage"
    uid, _, gid = users[-1].partition(":")
    assert uid.isdigit() and int(uid) == UID, users
    assert gid == "" or (gid.isdigit() and int(gid) != 0), users
    entry = [a for w, a in final if w == "ENTRYPOINT"]
    assert entry and "grasp-server" in entry[-1], entry
    exposed = " ".join(a for w, a in final if w == "EXPOSE").split()
    assert {"50051", "9090"} <= set(exposed), exposed


def test_every_variable_the_image_sets_is_a_server_flag():
    known = set(re.findall(r'env = "(GRASP_[A-Z_]+)"', CONFIG_RS.read_text()))
    assert known, "no flags found in config.rs"
    env = [a for w, a in instructions() if w == "ENV"]
    names = {part.split("=", 1)[0] for a in env for part in a.split() if "=" in part}
    assert names, "the image sets no GRASP_* variable"
    assert names <= known, names - known


def _start(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    line = proc.stdout.readline() if sel.select(timeout=30) else ""
    return proc, line


def test_the_binary_serves_as_uid_65532_on_a_read_only_root():
    binary = os.environ.get("GRASP_SERVER_BIN")
    if not binary:
        pytest.skip("GRASP_SERVER_BIN is not set (CI sets it to a built grasp-server)")
    for tool in ("unshare", "setpriv"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} (util-linux) is not installed")
    probe = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "true"], capture_output=True
    )
    if probe.returncode != 0:
        pytest.skip(f"no mount namespaces here: {probe.stderr.decode().strip()}")
    server = (
        f"mount -o remount,bind,ro / && exec setpriv --reuid={UID} --regid={UID} "
        f"--clear-groups {binary} --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 --log warn"
    )
    proc, line = _start(["unshare", "-m", "--propagation", "private", "sh", "-c", server])
    try:
        admin = re.search(r"admin=(\S+)", line)
        assert admin, f"no listening line: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"
        status = open(f"/proc/{proc.pid}/status").read()
        assert re.search(rf"^Uid:\s+{UID}\s", status, re.M), status
        for path, want in (("/live", "ok"), ("/ready", "ready")):
            with urllib.request.urlopen(f"http://{admin.group(1)}{path}", timeout=5) as r:
                assert r.status == 200 and want in r.read().decode(), path
        with urllib.request.urlopen(f"http://{admin.group(1)}/metrics", timeout=5) as r:
            assert "grasp_plans_in_flight" in r.read().decode()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
