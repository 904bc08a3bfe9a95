#!/usr/bin/env bash
# Create or refresh .venv idempotently and make sure the system library Open3D needs is present.
# Used by `make test` and `make demo`; safe to run any number of times.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=.venv

# 1. Debian package libusb-1.0-0 (Open3D fails to import without libusb-1.0.so.0).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing Debian package libusb-1.0-0 (needed by Open3D)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0) >/dev/null
  else
    echo "error: Open3D needs the system library libusb-1.0 (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)" >&2
    exit 1
  fi
fi

# 2. The virtual environment, reinstalled only when pyproject.toml changed.
[ -x "$VENV/bin/python" ] || { echo "[setup] creating $VENV"; "$PYTHON" -m venv "$VENV"; }
stamp="$VENV/.murre-install-stamp"
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || ! "$VENV/bin/python" -c "import murre, open3d, pycolmap, torch" 2>/dev/null; then
  echo "[setup] installing murre and its dependencies into $VENV"
    # torch first, pinned: the CPU wheel of this release is what the pin in pyproject.toml selects.
  "$VENV/bin/python" -m pip install -q "torch==2.13.0" >"$VENV/.pip-install.log" 2>&1 || { tail -20 "$VENV/.pip-install.log" >&2; exit 1; }
  "$VENV/bin/python" -m pip install -q -e ".[test]" >"$VENV/.pip-install.log" 2>&1 || { tail -20 "$VENV/.pip-install.log" >&2; exit 1; }
  "$VENV/bin/python" -c "import murre, open3d, pycolmap, torch, diffusers" || { echo "error: installation failed" >&2; exit 1; }
  echo "$want" > "$stamp"
fi

# 3. Headless Chromium for the report's browser test (tests/test_report.py loads report.html with the network
#    off and checks the WebGL 3D view is drawn; the test skips, saying why, where there is no Chromium).
if ! command -v chromium >/dev/null && ! command -v chromium-browser >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing Debian package chromium (the report's browser test)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null 2>&1 \
      || echo "[setup] warning: could not install chromium; tests/test_report.py's browser test will be skipped" >&2
  else
    echo "[setup] note: no chromium (Debian: sudo apt-get install chromium); the report's browser test will be skipped"
  fi
fi

# 4. nerfstudio's own dataparser for the export tests (tests/test_export.py parses the nerfstudio export with
#    it). Its dependencies pull a CUDA stack, so it goes in without them, with the few small modules its
#    dataparser and depth dataset import; pinned, as tested.
if ! "$VENV/bin/python" -c "import nerfstudio.data.dataparsers.nerfstudio_dataparser, nerfstudio.data.datasets.depth_dataset" 2>/dev/null; then
  echo "[setup] installing nerfstudio's dataparser (--no-deps) for the export tests"
  "$VENV/bin/python" -m pip install -q --no-deps "nerfstudio==1.1.5" "jaxtyping==0.3.11" "viser==1.1.1" \
    "msgspec==0.23.0" "websockets==17.4" "zstandard==0.26.0" >"$VENV/.pip-nerfstudio.log" 2>&1 \
    || echo "[setup] warning: nerfstudio did not install (see $VENV/.pip-nerfstudio.log); its export test will be skipped" >&2
fi
