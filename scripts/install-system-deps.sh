#!/usr/bin/env bash
# Debian packages the test suite needs: mbpoll (a real libmodbus master for interop tests),
# chromium (the dashboard's end-to-end test drives it headless through playwright),
# docker-compose (offline validation of docker-compose.yml), openssl (the security tutorial
# makes its certificates with it; the docs test runs it). Idempotent; needs root or sudo.
set -euo pipefail
pkgs=(mbpoll chromium docker-compose openssl)
missing=()
for p in "${pkgs[@]}"; do
  command -v "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then SUDO=""; elif command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
  echo "install-system-deps: need root to apt-get install ${missing[*]}" >&2; exit 1
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
