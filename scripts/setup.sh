#!/usr/bin/env bash
# Set up a development machine: the Debian packages handd needs (when missing), then .venv/ with the package
# and its extras. Idempotent; `make setup` runs it when pyproject.toml is newer than the last run.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="${HANDD_EXTRAS:-train,dev}"
apt_packages=(portaudio19-dev espeak-ng flite festival festvox-kallpc16k sox libasound2-plugins alsa-utils systemd)

missing=()
for package in "${apt_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
done
if [ "${#missing[@]}" -gt 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    sudo_cmd=()
    [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
    "${sudo_cmd[@]}" apt-get update -qq
    DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $("$python" --version)"
    "$python" -m venv .venv
    .venv/bin/pip install -q --upgrade pip
fi
echo "setup: installing handd[$extras] into .venv"
.venv/bin/pip install -q -e ".[$extras]"
.venv/bin/handd --version
