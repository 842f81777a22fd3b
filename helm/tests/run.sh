#!/usr/bin/env bash
# Runs the Helm chart tests: a virtual environment in target/helm-venv (made once, reused),
# the pinned requirements from PyPI, then pytest. Needs python3 (3.11 or newer) and PyPI;
# arguments go to pytest. GRASP_SERVER_BIN / GRASP_METRICS_FILE turn on the live checks
# (see test_chart.py), promtool on PATH the rule checks.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${HELM_TEST_VENV:-$root/target/helm-venv}"
py="$venv/bin/python"

if ! "$py" -m pip --version >/dev/null 2>&1; then
  rm -rf "$venv"
  mkdir -p "$(dirname "$venv")"
  if ! python3 -m venv "$venv" 2>/dev/null; then
    # Debian without python3-venv has no ensurepip: make the venv bare and install pip from
    # its wheel on PyPI (a wheel is a zip that Python can run pip from).
    rm -rf "$venv"
    python3 -m venv --without-pip "$venv"
    "$py" - <<'PY'
import hashlib, json, os, re, subprocess, sys, tempfile, urllib.parse, urllib.request
from pathlib import Path
index = os.environ.get("PIP_INDEX_URL", "https://pypi.org/simple").rstrip("/") + "/pip/"
request = urllib.request.Request(index, headers={"Accept": "application/vnd.pypi.simple.v1+json"})
with urllib.request.urlopen(request, timeout=60) as r:
    files = json.load(r)["files"]
def version(f):
    m = re.fullmatch(r"pip-([0-9]+(?:\.[0-9]+)*)-py3-none-any\.whl", f["filename"])
    return tuple(map(int, m.group(1).split("."))) if m and not f.get("yanked") else ()
wheel = max(files, key=version)
path = Path(tempfile.mkdtemp()) / wheel["filename"]
with urllib.request.urlopen(urllib.parse.urljoin(index, wheel["url"]), timeout=300) as r:
    path.write_bytes(r.read())
want = wheel.get("hashes", {}).get("sha256")
assert not want or hashlib.sha256(path.read_bytes()).hexdigest() == want, f"{path.name}: bad sha256"
subprocess.run([sys.executable, f"{path}/pip", "install", "--no-index", "--quiet", str(path)], check=True)
PY
  fi
fi

"$py" -m pip install --quiet --disable-pip-version-check -r "$here/requirements.txt"
cd "$here"
export PYTHONDONTWRITEBYTECODE=1
exec "$py" -m pytest -p no:cacheprovider --rootdir "$here" "$@" "$here"
