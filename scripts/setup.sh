#!/usr/bin/env bash
# Installs everything landing-rig needs, idempotently: Debian packages (only those
# missing), a Python virtual environment with the independent test peers, and a
# release build of the workspace. Both README commands and .ci/run call it.
set -euo pipefail
cd "$(dirname "$0")/.."

# fonts-dejavu-core: the review plots' labels; chromium and chromium-driver: the
# dashboard's browser tests.
DEBIAN_PACKAGES=(build-essential pkg-config clang libclang-dev libopencv-dev fonts-dejavu-core chromium chromium-driver)
PYTHON_REQUIREMENTS=tests/requirements.txt
VENV=.venv

missing=()
for p in "${DEBIAN_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

stamp="$VENV/.requirements.sha256"
want=$(sha256sum "$PYTHON_REQUIREMENTS" | cut -d' ' -f1)
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: creating the Python environment in $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
  "$VENV/bin/pip" install -q -r "$PYTHON_REQUIREMENTS"
  echo "$want" > "$stamp"
fi

cargo build --release --workspace --quiet
