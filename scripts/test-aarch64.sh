#!/usr/bin/env bash
# `make test-aarch64`: handd on arm64 (the Jetson's architecture) in an emulated Debian 12 root.
#
#   scripts/test-aarch64.sh [full|smoke]     (default full; run as root)
#
# 1. host tools: debootstrap, and qemu-user >= 8 (on Debian 12 from bookworm-backports, which this script
#    adds to the apt sources when it is missing: bookworm's own qemu 7.2 crashes or computes wrong results
#    inside LiteRT's XNNPACK kernels);
# 2. binfmt_misc: qemu-aarch64 registered with the F flag (the kernel keeps the interpreter open, so it runs
#    inside the chroot too); mounted and registered here when missing;
# 3. the root: Debian 12 arm64 (Python 3.11), made once with debootstrap from Debian's packages and cached in
#    $HANDD_AARCH64_CACHE (default /var/cache/handd-aarch64), outside the repository; pip's cache lives in the
#    root, so a second run downloads and compiles nothing;
# 4. the checkout's files are copied into the root and `make install` runs there for real (as root, no
#    DESTDIR: the handd user, /opt/handd, /etc/handd, the unit, the udev rule);
# 5. smoke: `handd classify` on tests/data/*.wav with both shipped models, compared byte for byte with this
#    machine's (x86-64) output, and a short `handd replay` whose command, gesture and dac records must equal
#    x86-64's;
# 6. full only: the not-slow test suite in a dev venv in the root (`.[dev]`), with the deselections below,
#    and every shipped model loaded on the oldest supported TFLite runtime.
#
# Environment: HANDD_AARCH64_CACHE (the cache folder), HANDD_AARCH64_MIRROR (the Debian mirror),
# HANDD_AARCH64_HOST_PYTHON (the x86-64 interpreter for the reference output, default .venv/bin/python),
# HANDD_AARCH64_CA (the CA bundle pip in the root trusts, default this machine's).
# Each step prints its time; the summary goes to $HANDD_AARCH64_CACHE/last-run.txt too.
set -euo pipefail

src="$(cd "$(dirname "$0")/.." && pwd)"
mode="${1:-full}"
case "$mode" in full | smoke) ;; *) echo "usage: $0 [full|smoke]" >&2; exit 2 ;; esac
cache="${HANDD_AARCH64_CACHE:-/var/cache/handd-aarch64}"
mirror="${HANDD_AARCH64_MIRROR:-http://deb.debian.org/debian}"
host_python="${HANDD_AARCH64_HOST_PYTHON:-$src/.venv/bin/python}"
host_ca="${HANDD_AARCH64_CA:-/etc/ssl/certs/ca-certificates.crt}"
suite=bookworm
root="$cache/root"
# What the root needs: Python 3.11 with venv and headers, a compiler and PortAudio's headers (PyAudio is
# built from source on aarch64), make (the installer), the ALSA library (the capture tests).
packages="python3,python3-venv,python3-dev,gcc,libc6-dev,make,portaudio19-dev,ca-certificates"
stamp="$root/.handd-packages-$(echo "$suite $packages" | sha256sum | cut -c1-12)"
summary=()

say() { echo "test-aarch64: $*"; }
die() { echo "test-aarch64: error: $*" >&2; exit 1; }

step() {
    local name="$1" started elapsed
    shift
    say "== $name"
    started=$(date +%s)
    "$@"
    elapsed=$(($(date +%s) - started))
    summary+=("$(printf '%-34s %5d s' "$name" "$elapsed")")
    say "== $name: ${elapsed} s"
}

qemu_major() { "$1" --version 2>/dev/null | sed -n 's/^qemu-aarch64 version \([0-9]*\).*/\1/p'; }

find_qemu() {
    local candidate
    for candidate in qemu-aarch64-static qemu-aarch64; do
        command -v "$candidate" >/dev/null && { command -v "$candidate"; return; }
    done
}

host_tools() {
    [ "$(id -u)" -eq 0 ] || die "run as root (debootstrap, chroot and binfmt_misc need it)"
    local qemu apt_needed=()
    command -v debootstrap >/dev/null || apt_needed+=(debootstrap)
    qemu="$(find_qemu)"
    if [ -z "$qemu" ] || [ "$(qemu_major "$qemu")" -lt 8 ]; then
        # shellcheck disable=SC1091
        . /etc/os-release
        if [ "${VERSION_CODENAME:-}" = bookworm ]; then
            if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
                say "adding bookworm-backports to the apt sources (qemu-user >= 8)"
                cat >/etc/apt/sources.list.d/bookworm-backports.sources <<EOF
Types: deb
URIs: $mirror
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
            fi
            apt_needed+=(qemu-user-static/bookworm-backports)
        else
            apt_needed+=(qemu-user-static)
        fi
    fi
    command -v unshare >/dev/null || apt_needed+=(util-linux)
    if [ "${#apt_needed[@]}" -gt 0 ]; then
        say "installing ${apt_needed[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${apt_needed[@]}" >/dev/null
    fi
    qemu="$(find_qemu)"
    [ -n "$qemu" ] && [ "$(qemu_major "$qemu")" -ge 8 ] \
        || die "need qemu-user >= 8, found ${qemu:-none} ($(qemu_major "${qemu:-false}"))"
    say "$("$qemu" --version | head -1)"
}

binfmt() {
    local dir=/proc/sys/fs/binfmt_misc entry interpreter qemu
    qemu="$(readlink -f "$(find_qemu)")"
    if [ ! -e "$dir/register" ]; then
        mount -t binfmt_misc binfmt_misc "$dir" \
            || die "binfmt_misc is not mounted and cannot be: the arm64 root cannot run its own programs"
    fi
    entry="$dir/qemu-aarch64"
    if [ -e "$entry" ]; then
        interpreter="$(sed -n 's/^interpreter //p' "$entry")"
        if grep -q '^enabled' "$entry" && grep -q '^flags:.*F' "$entry" \
            && [ "$(qemu_major "$(readlink -f "$interpreter")")" -ge 8 ]; then
            say "binfmt: qemu-aarch64 registered ($interpreter)"
            return
        fi
        say "binfmt: replacing the qemu-aarch64 entry ($interpreter: not qemu >= 8 with the F flag)"
        echo -1 >"$entry"
    fi
    # The magic and mask of an aarch64 ELF executable (as in qemu's own binfmt configuration).
    printf '%s' ":qemu-aarch64:M::\\x7f\\x45\\x4c\\x46\\x02\\x01\\x01\\x00\\x00\\x00\\x00\\x00\\x00\\x00\\x00\\x00\\x02\\x00\\xb7\\x00:\\xff\\xff\\xff\\xff\\xff\\xff\\xff\\x00\\xff\\xff\\xff\\xff\\xff\\xff\\xff\\xff\\xfe\\xff\\xff\\xff:$qemu:F" \
        >"$dir/register" || die "could not register qemu-aarch64 with binfmt_misc"
    say "binfmt: registered $qemu for aarch64 executables"
}

# The root: debootstrap once (with the packages, which is faster than installing them after); a changed
# package list is installed into the cached root with apt, not by a new debootstrap.
make_root() {
    if [ ! -e "$root/.handd-debootstrap-done" ]; then
        rm -rf "$root" "$root.new"
        mkdir -p "$cache/debs"
        say "root: debootstrap $suite arm64 into $root (once; many minutes under emulation)"
        debootstrap --arch=arm64 --variant=minbase --cache-dir="$cache/debs" --include="$packages" \
            "$suite" "$root.new" "$mirror" >"$cache/debootstrap.log" 2>&1 \
            || { tail -20 "$cache/debootstrap.log" >&2; die "debootstrap failed (log: $cache/debootstrap.log)"; }
        rm -f "$root.new"/var/cache/apt/archives/*.deb
        touch "$root.new/.handd-debootstrap-done" "$root.new/${stamp##*/}"
        mv "$root.new" "$root"
    elif [ ! -e "$stamp" ]; then
        say "root: installing the package list into the cached root"
        local install="DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends"
        install="$install $(echo "$packages" | tr ',' ' ')"
        # apt-get update takes minutes under emulation: only when the lists do not have a package.
        in_root /bin/sh -c "{ $install || { apt-get update -qq && $install; }; } && rm -f /var/cache/apt/archives/*.deb" \
            >"$cache/apt.log" 2>&1 \
            || { tail -20 "$cache/apt.log" >&2; die "apt-get failed in the root (log: $cache/apt.log)"; }
        rm -f "$root"/.handd-packages-*
        touch "$stamp"
    else
        say "root: cached in $root"
    fi
}

# Run a command inside the root: a private mount namespace (the /proc, /dev and /sys mounts vanish with it),
# chroot, a clean environment. pip's cache stays in the root.
in_root() {
    cp -L /etc/resolv.conf "$root/etc/resolv.conf" 2>/dev/null || true
    # pip in the root trusts what this machine's pip trusts (a TLS-inspecting proxy's CA, say).
    local ca=()
    if [ -r "$host_ca" ]; then
        cp -L "$host_ca" "$root/etc/ssl/certs/handd-host-ca.crt"
        ca=(PIP_CERT=/etc/ssl/certs/handd-host-ca.crt)
    fi
    unshare --mount --propagation private -- /bin/sh -c '
        root="$1"; shift
        mount -t proc proc "$root/proc" && mount --rbind /dev "$root/dev" && mount -t sysfs sys "$root/sys" \
            && mount -t tmpfs tmpfs "$root/tmp" && exec chroot "$root" "$@"' sh "$root" \
        /usr/bin/env -i HOME=/root PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        LANG=C.UTF-8 PIP_CACHE_DIR=/var/cache/pip PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore \
        "${ca[@]}" "$@"
}

copy_source() {
    rm -rf "$root/src"
    mkdir -p "$root/src"
    if git -C "$src" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
        # The checkout's tracked files as they are in the work tree (what a clone of this commit would hold).
        (cd "$src" && git ls-files -z --cached --others --exclude-standard | while IFS= read -r -d '' f; do
            [ -e "$f" ] && printf '%s\0' "$f"; done | tar --null -T - -cf -) | tar -C "$root/src" -xf -
    else
        tar -C "$src" --exclude=.venv --exclude=__pycache__ -cf - . | tar -C "$root/src" -xf -
    fi
}

install_in_root() {
    in_root /bin/sh -c 'cd /src && make install' >"$cache/install.log" 2>&1 \
        || { tail -30 "$cache/install.log" >&2; die "make install failed in the arm64 root (log: $cache/install.log)"; }
    grep -E '^install: ' "$cache/install.log" || true
    in_root /opt/handd/bin/handd --version
}

classify_both() {
    local model out=0
    # The keyword models (sidecar handd-model/1); the speaker encoder is checked by tests/test_runtime.py.
    for model in $(cd "$src" && grep -l '"format": "handd-model/1"' models/*.json | sed 's/\.json$/.tflite/'); do
        local name
        name="$(basename "$model" .tflite)"
        (cd "$src" && PYTHONPATH="$src" "$host_python" -m handd.cli classify --model "$model" tests/data/*.wav \
            >"$cache/classify-$name.x86_64.jsonl" 2>/dev/null) || true
        in_root /bin/sh -c "cd /src && /opt/handd/bin/handd classify --model $model tests/data/*.wav" \
            >"$cache/classify-$name.aarch64.jsonl" 2>/dev/null || true
        local lines
        lines=$(wc -l <"$cache/classify-$name.aarch64.jsonl")
        [ "$lines" -gt 0 ] || die "handd classify printed nothing on aarch64 ($name)"
        if cmp -s "$cache/classify-$name.x86_64.jsonl" "$cache/classify-$name.aarch64.jsonl"; then
            say "classify $name: $lines clips, aarch64 output identical to x86-64"
        else
            diff "$cache/classify-$name.x86_64.jsonl" "$cache/classify-$name.aarch64.jsonl" | head -20 >&2
            out=1
        fi
    done
    [ "$out" = 0 ] || die "handd classify differs between aarch64 and x86-64 (files in $cache)"
}

# The first 13 s of the demo recording (armed by "on", two poses, an unknown word) through `handd replay`:
# the command, gesture and dac records (the public contract, less the wall-clock fields) must equal x86-64's.
replay_both() {
    local clip="$root/replay-13s.wav" commands
    "$host_python" - "$src/demo/demo.wav" "$clip" <<'EOF'
import sys, wave
with wave.open(sys.argv[1]) as r, wave.open(sys.argv[2], "wb") as w:
    w.setparams(r.getparams())
    w.writeframes(r.readframes(13 * r.getframerate()))
EOF
    (cd "$src" && PYTHONPATH="$src" "$host_python" -m handd.cli replay "$clip" 2>/dev/null) \
        | filter_records >"$cache/replay.x86_64.jsonl"
    # The installed config names the installed model (the package's default path is the checkout's).
    in_root /opt/handd/bin/handd replay /replay-13s.wav --config /etc/handd/handd.yaml 2>/dev/null \
        | filter_records >"$cache/replay.aarch64.jsonl"
    rm -f "$clip"
    commands=$(grep -c '"command"' "$cache/replay.aarch64.jsonl" || true)
    [ "$commands" -gt 0 ] || die "handd replay on aarch64 recognized no command"
    cmp -s "$cache/replay.x86_64.jsonl" "$cache/replay.aarch64.jsonl" || {
        diff "$cache/replay.x86_64.jsonl" "$cache/replay.aarch64.jsonl" | head -20 >&2
        die "handd replay differs between aarch64 and x86-64 (files in $cache)"
    }
    say "replay: $commands commands, $(grep -c '"dac"' "$cache/replay.aarch64.jsonl") dac writes, identical to x86-64"
}

filter_records() {
    "$host_python" -c '
import json, sys
for line in sys.stdin:
    try:
        r = json.loads(line)
    except ValueError:
        continue
    if r.get("event") in ("command", "gesture", "dac"):
        print(json.dumps({k: r.get(k) for k in ("event", "word", "pose", "channel", "code", "audio_t", "confidence")}))
'
}

# The test suite's architecture-dependent part (a documented subset: the whole not-slow suite takes too
# long under emulation): the model runtime and features, the real PyAudio/ALSA capture stack (PyAudio is
# compiled from source on aarch64), the I2C framing, the config, the installer's platform checks, the unit
# checks, and every shipped model on the oldest supported runtime (tests/test_runtime.py, slow included).
# The dev venv has `.[dev]` only, no train extra (no TensorFlow under emulation), so this is also the check
# that those tests need nothing from it.
test_files=(
    tests/test_runtime.py tests/test_classify.py tests/test_features.py tests/test_wavfile.py
    tests/test_capture.py tests/test_selftest.py tests/test_ltc2605.py tests/test_i2c_node.py
    tests/test_settings.py tests/test_platform.py tests/test_unit.py tests/test_systemd.py tests/test_synth.py
)
# Left out: every other test file (the daemon and control end-to-end runs, the state machines, training,
# evaluation, the bench): pure Python logic that does not depend on the architecture, and together they
# would take hours under emulation on this 2-core machine. Nothing inside the files above is deselected.

dev_venv() {
    local want
    want="$(sha256sum "$src/pyproject.toml" | cut -c1-12)"
    if [ "$(cat "$root/opt/handd-dev/.pyproject" 2>/dev/null)" = "$want" ]; then
        say "dev venv: cached (/opt/handd-dev, .[dev])"
        return
    fi
    in_root /bin/sh -c 'rm -rf /opt/handd-dev && python3 -m venv /opt/handd-dev \
        && /opt/handd-dev/bin/pip install -q "/src[dev]"' >"$cache/dev-venv.log" 2>&1 \
        || { tail -30 "$cache/dev-venv.log" >&2; die "the dev venv failed (log: $cache/dev-venv.log)"; }
    echo "$want" >"$root/opt/handd-dev/.pyproject"
}

run_tests() {
    if ! in_root /bin/sh -c "cd /src && PYTHONPATH=/src /opt/handd-dev/bin/python -m pytest -q \
        -p no:cacheprovider -m 'not hardware' ${test_files[*]}" 2>&1 | tee "$cache/pytest.log" | tail -15; then
        die "tests failed on aarch64 (log: $cache/pytest.log)"
    fi
}

summarize() {
    {
        echo "make test-aarch64 ($mode), $(date -u +%Y-%m-%dT%H:%MZ), $(nproc) cores"
        printf '%s\n' "${summary[@]}"
    } | tee "$cache/last-run.txt"
}

mkdir -p "$cache"
started_all=$(date +%s)
step "host tools (qemu-user, debootstrap)" host_tools
step "binfmt_misc" binfmt
step "arm64 root (debootstrap)" make_root
step "copy the checkout" copy_source
step "make install in the root" install_in_root
step "classify, both models vs x86-64" classify_both
step "replay 13 s vs x86-64" replay_both
if [ "$mode" = full ]; then
    step "dev venv in the root (.[dev])" dev_venv
    step "tests (subset) on aarch64" run_tests
fi
summary+=("$(printf '%-34s %5d s' "total" "$(($(date +%s) - started_all))")")
summarize
