#!/usr/bin/env bash
# Idempotent setup for a fresh Debian 12 (bookworm) machine without a GPU:
#   1. a Vulkan driver SAPIEN accepts (Mesa >= 25 lavapipe from bookworm-backports) when no NVIDIA driver is present;
#   2. a virtual environment in .venv with the project installed (editable) and its pinned dependencies.
# Safe to run repeatedly; it only adds the backports suite beside the system's own apt sources.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV=${DNACT_VENV:-$ROOT/.venv}
PY=${PYTHON:-python3}

log() { printf '[setup] %s\n' "$*" >&2; }

need_vulkan() {
  # NVIDIA machines use SAPIEN's GPU renderer through the NVIDIA ICD.
  if command -v nvidia-smi >/dev/null 2>&1 && ls /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json >/dev/null 2>&1; then
    return 1
  fi
  # Mesa >= 25 lavapipe already installed?
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  case "$v" in 2[5-9].*|[3-9][0-9].*) return 1 ;; esac
  return 0
}

if [ -f /etc/debian_version ] && need_vulkan; then
  if [ "$(id -u)" != 0 ]; then
    SUDO=sudo
  else
    SUDO=
  fi
  src=/etc/apt/sources.list.d/dnact-bookworm-backports.sources
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    log "adding Debian bookworm-backports to apt sources ($src)"
    $SUDO tee "$src" >/dev/null <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  log "installing Mesa lavapipe (Vulkan on CPU) from bookworm-backports"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports \
    mesa-vulkan-drivers libvulkan1 >/dev/null
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
else
  log "Vulkan driver present; skipping system packages"
fi
if [ -f /etc/debian_version ] && ! dpkg-query -W -f='${Status}' libusb-1.0-0 2>/dev/null | grep -q installed; then
  DEBIAN_FRONTEND=noninteractive ${SUDO:-} apt-get install -y -qq libusb-1.0-0 >/dev/null || true
fi

if [ ! -x "$VENV/bin/python" ]; then
  log "creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.dnact-installed"
LOCK=requirements.lock
hash=$(cat pyproject.toml "$LOCK" 2>/dev/null | sha256sum | cut -c1-16)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$hash" ]; then
  log "installing dnact-rl and its locked dependencies ($LOCK) into $VENV"
  "$VENV/bin/python" -m pip install -q --upgrade "pip<26" setuptools wheel
  # torch first, exactly pinned, so no later resolver step can swap it for a CUDA build.
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  if [ -f "$LOCK" ] && [ -z "${DNACT_NO_LOCK:-}" ]; then
    # the exact versions measured to work together (README "Installation" says how to refresh the lock)
    "$VENV/bin/python" -m pip install -q -r "$LOCK"
    "$VENV/bin/python" -m pip install -q --no-deps -e .
  else
    "$VENV/bin/python" -m pip install -q -e ".[test]" "torch==2.13.0"
  fi
  "$VENV/bin/python" -m pip check >&2 || log "warning: pip check reports conflicts (see above)"
  echo "$hash" > "$stamp"
else
  log "virtual environment up to date"
fi
# The editable install must resolve the packages as regular packages from any folder.
if ! (cd / && "$VENV/bin/python" -c "import dnact_rl.cli, flows.full_pipeline, storage.checkpoints") >/dev/null 2>&1; then
  log "re-linking the editable install"
  "$VENV/bin/python" -m pip install -q --no-deps -e .
fi
log "done: $VENV"
