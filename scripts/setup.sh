#!/usr/bin/env bash
# Set-up for phongfit on a fresh Debian machine: the Debian packages it needs
# (installed when missing and running as root; otherwise the apt-get line is
# printed), then .venv with phongfit and all its extras at pinned versions.
# `setup.sh lint`: only .venv-lint, a small venv with ruff at its pinned version
# (what `make lint` runs; no Debian package, no JAX, no phongfit).
# Idempotent: a second run with nothing changed installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

if [ "${1:-}" = "lint" ]; then
  LINT=.venv-lint
  if [ ! -x "$LINT/bin/python" ]; then
    echo "setup: creating $LINT"
    "$PYTHON" -m venv "$LINT"
  fi
  if [ ! -f "$LINT/.stamp-install" ] || [ constraints.txt -nt "$LINT/.stamp-install" ]; then
    echo "setup: installing ruff into $LINT (pinned by constraints.txt)"
    "$LINT/bin/python" -m pip install -q --disable-pip-version-check -c constraints.txt ruff
    touch "$LINT/.stamp-install"
  fi
  exit 0
fi

APT_PKGS=(libllvm19 libegl1 libegl-mesa0 libgl1-mesa-dri)
missing=()
for p in "${APT_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "setup: missing Debian packages; run as root: apt-get install -y ${missing[*]}" >&2
  fi
fi

VENV=.venv
STAMP="$VENV/.stamp-install"
if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ] || [ constraints.txt -nt "$STAMP" ]; then
  echo "setup: installing phongfit[all] into $VENV (pinned by constraints.txt)"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[all]"
  touch "$STAMP"
fi
