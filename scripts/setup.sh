#!/usr/bin/env bash
# Set up a development machine: the Debian packages handd needs (when missing), then .venv/ with the package
# and the extras asked for. Idempotent; make runs it when pyproject.toml is newer than the last run.
#
#   HANDD_EXTRAS=""           the runtime only: numpy, scipy, ai-edge-litert, PyAudio... (`make demo`; what the
#                             device gets)
#   HANDD_EXTRAS=train,dev    + TensorFlow and the synthesizers (about 1.7 GB) and the test tools (`make test`,
#                             `make lint`, `make model`: the default)
#   HANDD_EXTRAS=train,dev,bench  + the other recognizers (`make bench`)
set -euo pipefail
cd "$(dirname "$0")/.."

extras="${HANDD_EXTRAS-train,dev}"
# PyAudio is compiled against PortAudio; arecord checks a microphone.
apt_packages=(portaudio19-dev alsa-utils)
case ",$extras," in *,train,*) apt_packages+=(espeak-ng flite festival festvox-kallpc16k sox) ;; esac
# The tests: systemd-analyze (tests/test_systemd.py), ALSA's plugins (the capture tests' PCMs), make.
case ",$extras," in *,dev,*) apt_packages+=(libasound2-plugins systemd make) ;; esac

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
target="."
[ -n "$extras" ] && target=".[$extras]"
echo "setup: installing handd${extras:+[$extras]} into .venv"
.venv/bin/pip install -q -e "$target"
.venv/bin/handd --version
