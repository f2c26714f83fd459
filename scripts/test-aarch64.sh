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
#    root, so a reinstall compiles nothing (PyAudio's wheel, built once, is kept there);
# 4. the checkout's files are copied into the root and `make install` runs there for real (as root, no
#    DESTDIR: the handd user, /opt/handd, /etc/handd, the unit, the udev rule); a second run with the same
#    install inputs (handd/, models/, etc/, systemd/, pyproject.toml, scripts/install.sh) keeps that install;
# 5. smoke: `handd classify` on the fixture clips with every keyword model, the speaker encoder's embeddings
#    and the Silero VAD's probabilities (the float32 models on four of the clips: emulated, they are slow),
#    and a short `handd replay` of demo.wav with the int8 model, each
#    compared with this machine's (x86-64) output (scripts/aarch64_models.py: byte for byte for the int8
#    models, within a stated float tolerance for the float32 ones);
# 6. full only: the documented test subset below in a dev venv in the root (the installed venv's packages
#    and pytest).
#
# Environment: HANDD_AARCH64_CACHE (the cache folder), HANDD_AARCH64_MIRROR (the Debian mirror),
# HANDD_AARCH64_HOST_PYTHON (the x86-64 interpreter for the reference output, default .venv/bin/python),
# HANDD_AARCH64_CA (the CA bundle pip in the root trusts, default this machine's), HANDD_AARCH64_REINSTALL=1
# (run `make install` in the root even when its inputs are unchanged).
# Each step prints its start and its time; the summary goes to $HANDD_AARCH64_CACHE/last-run.txt too. A
# failure is one line, `test-aarch64: FAILED in step "<step>": <what>`, naming the log to read.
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

current_step="start"
failed_reported=0

say() { echo "test-aarch64: $*"; }
# One line that names the step, then the exit (the EXIT trap stays quiet after it).
die() {
    echo "test-aarch64: FAILED in step \"$current_step\": $*" >&2
    failed_reported=1
    exit 1
}
# Whatever else stops the script (set -e, a signal) gets the same one line.
on_exit() {
    local status=$?
    if [ "$status" -ne 0 ] && [ "$failed_reported" = 0 ]; then
        echo "test-aarch64: FAILED in step \"$current_step\" (exit status $status)" >&2
    fi
}
trap on_exit EXIT

step() {
    local name="$1" started elapsed
    shift
    current_step="$name"
    say "== $name ($(date -u +%H:%M:%S))"
    started=$(date +%s)
    "$@"
    elapsed=$(($(date +%s) - started))
    summary+=("$(printf '%-40s %5d s' "$name" "$elapsed")")
    say "== $name: ${elapsed} s"
}

qemu_major() { "$1" --version 2>/dev/null | sed -n 's/^qemu-aarch64 version \([0-9]*\).*/\1/p'; }

# The qemu-aarch64 on PATH, or nothing (status 0 either way: the callers assign it under set -e, and a fresh
# machine has none yet).
find_qemu() {
    local candidate
    for candidate in qemu-aarch64-static qemu-aarch64; do
        command -v "$candidate" >/dev/null && { command -v "$candidate"; return 0; }
    done
    return 0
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

# What the installed code, config, unit and models are made of: a second run with the same files keeps the
# installed /opt/handd (HANDD_AARCH64_REINSTALL=1 installs again anyway). The README and INSTALL.md that
# `make install` also copies change nothing that runs, so they are left out.
install_inputs() {
    (cd "$root/src" && find Makefile pyproject.toml scripts/install.sh etc systemd handd models -type f \
        ! -name '*.pyc' -print0 | LC_ALL=C sort -z | xargs -0 sha256sum) | sha256sum | cut -c1-16
}

install_in_root() {
    local want stamp_file="$root/.handd-installed-from"
    want="$(install_inputs)"
    if [ "${HANDD_AARCH64_REINSTALL:-0}" != 1 ] && [ -x "$root/opt/handd/bin/handd" ] \
        && [ "$(cat "$stamp_file" 2>/dev/null)" = "$want" ]; then
        say "make install: cached (/opt/handd was installed from the same files; HANDD_AARCH64_REINSTALL=1 redoes it)"
    else
        rm -f "$stamp_file"
        say "make install in the root (log: $cache/install.log)"
        in_root /bin/sh -c 'cd /src && make install' >"$cache/install.log" 2>&1 \
            || { tail -30 "$cache/install.log" >&2; die "make install failed in the arm64 root (log: $cache/install.log)"; }
        grep -E '^install: ' "$cache/install.log" || true
        echo "$want" >"$stamp_file"
    fi
    say "installed: $(in_root /opt/handd/bin/handd --version 2>&1), $(in_root /opt/handd/bin/python -c \
        'import importlib.metadata as m; print(", ".join(p + " " + m.version(p) for p in ("numpy", "ai-edge-litert")))')"
}

# The labelled fixture clips (five_felix_3.wav ...), relative to the checkout: not the broken files that
# the error tests keep beside them (handd classify reports those and exits 1).
labelled_clips() {
    (cd "$src" && for clip in tests/data/*.wav; do
        case "$(basename "$clip")" in zero_* | one_* | two_* | three_* | four_* | five_* | on_* | off_* | unknown_*)
            echo "$clip" ;;
        esac
    done)
}

# The float32 models run about 800 times slower under qemu than natively here (Whisper: about 25 s of
# emulated CPU per 1.5 s window, against 30 ms), so they get four of the clips (four words, three sources);
# the int8 keyword models get all of them.
float_clips="tests/data/two_felix_3.wav tests/data/off_sc2test_0.wav tests/data/five_fsdd_2.wav tests/data/unknown_felix_3.wav"

# Every keyword model (sidecar handd-model/1) through `handd classify` on the fixture clips, here with this
# checkout and in the root with the installed package; scripts/aarch64_models.py compares them (TOLERANCE:
# the int8 models byte for byte, the float Whisper model to its printed rounding).
classify_both() {
    local model name out=0 all clips
    all="$(labelled_clips | tr '\n' ' ')"
    [ -n "$all" ] || die "no labelled clips in $src/tests/data"
    for model in $(cd "$src" && grep -l '"format": "handd-model/1"' models/*.json | sed 's/\.json$/.tflite/'); do
        name="$(basename "$model" .tflite)"
        clips="$all"
        grep -q '"quantization": "float' "$src/${model%.tflite}.json" && clips="$float_clips"
        say "classify $name: $(echo "$clips" | wc -w) clips"
        (cd "$src" && PYTHONPATH="$src" "$host_python" -m handd.cli classify --model "$model" $clips \
            >"$cache/classify-$name.x86_64.jsonl" 2>"$cache/classify-$name.x86_64.log") \
            || die "handd classify failed on x86-64 ($name; log: $cache/classify-$name.x86_64.log)"
        in_root /bin/sh -c "cd /src && /opt/handd/bin/handd classify --model /opt/handd/share/handd/models/$name.tflite $clips" \
            >"$cache/classify-$name.aarch64.jsonl" 2>"$cache/classify-$name.aarch64.log" \
            || die "handd classify failed on aarch64 ($name; log: $cache/classify-$name.aarch64.log)"
        compare_models "$cache/classify-$name.x86_64.jsonl" "$cache/classify-$name.aarch64.jsonl" "$name" || out=1
    done
    [ "$out" = 0 ] || die "handd classify differs between aarch64 and x86-64 beyond the tolerance (files in $cache)"
}

compare_models() {
    "$host_python" "$src/scripts/aarch64_models.py" compare "$@" | sed 's/^/test-aarch64: /'
    return "${PIPESTATUS[0]}"
}

# onnxruntime (the `vad` extra; the same version as this machine's) goes into /opt/handd-vad, so the venv
# stays as `make install` made it. Once; again when this machine's version changes.
vad_runtime() {
    local ort
    ort="$("$host_python" -c 'import importlib.metadata as m; print(m.version("onnxruntime"))' 2>/dev/null)" \
        || die "this machine's $host_python has no onnxruntime (pip install 'handd[vad]')"
    if [ "$(cat "$root/opt/handd-vad/.complete" 2>/dev/null)" = "$ort" ]; then
        say "onnxruntime $ort: cached in /opt/handd-vad"
        return
    fi
    say "onnxruntime $ort into /opt/handd-vad (log: $cache/vad.log)"
    in_root /bin/sh -c "rm -rf /opt/handd-vad && /opt/handd/bin/pip install -q --no-deps --target /opt/handd-vad \
        onnxruntime==$ort && echo $ort >/opt/handd-vad/.complete" >"$cache/vad.log" 2>&1 \
        || { tail -20 "$cache/vad.log" >&2; die "onnxruntime $ort did not install in the root (log: $cache/vad.log)"; }
}

# The float models beside the keyword models, on the float clips: the speaker encoder (ge2e.tflite) embeds
# each clip, and the trigger's Silero VAD (ONNX) scores each 512-sample chunk; the installed package must
# find the installed ONNX model (handd.listen.vad.silero_model).
float_models_both() {
    local clips="$float_clips"
    # shellcheck disable=SC2086
    (cd "$src" && PYTHONPATH="$src" "$host_python" scripts/aarch64_models.py outputs models $clips \
        >"$cache/models.x86_64.jsonl" 2>"$cache/models.x86_64.log") \
        || die "scripts/aarch64_models.py failed on x86-64 (log: $cache/models.x86_64.log)"
    in_root /bin/sh -c "cd /src && PYTHONPATH=/opt/handd-vad /opt/handd/bin/python scripts/aarch64_models.py \
        outputs /opt/handd/share/handd/models $clips" \
        >"$cache/models.aarch64.jsonl" 2>"$cache/models.aarch64.log" \
        || die "scripts/aarch64_models.py failed on aarch64 (log: $cache/models.aarch64.log)"
    local out=0
    compare_models "$cache/models.x86_64.jsonl" "$cache/models.aarch64.jsonl" ge2e || out=1
    compare_models "$cache/models.x86_64.jsonl" "$cache/models.aarch64.jsonl" silero || out=1
    [ "$out" = 0 ] || die "the float models differ between aarch64 and x86-64 beyond the tolerance (files in $cache)"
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
    # Both sides run the installed configuration (etc/handd.yaml) with the int8 keyword model (kws.tflite,
    # the low-power option): the default Whisper model would cost about 25 s of emulated CPU per utterance,
    # and classify above has compared it already. On x86-64 the model paths name the checkout's models.
    sed 's|^\(  path: /opt/handd/share/handd/models/\)whisper.tflite|\1kws.tflite|' "$src/etc/handd.yaml" \
        >"$root/etc/handd/handd.kws.yaml"
    grep -q '^  path: /opt/handd/share/handd/models/kws.tflite' "$root/etc/handd/handd.kws.yaml" \
        || die "etc/handd.yaml has no model.path line naming whisper.tflite to replace"
    sed "s|/opt/handd/share/handd/models/|$src/models/|" "$root/etc/handd/handd.kws.yaml" >"$cache/handd.x86_64.yaml"
    (cd "$src" && PYTHONPATH="$src" "$host_python" -m handd.cli replay "$clip" --config "$cache/handd.x86_64.yaml" \
        >"$cache/replay.x86_64.log" 2>&1) || die "handd replay failed on x86-64 (log: $cache/replay.x86_64.log)"
    in_root /opt/handd/bin/handd replay /replay-13s.wav --config /etc/handd/handd.kws.yaml >"$cache/replay.aarch64.log" 2>&1 \
        || die "handd replay failed on aarch64 (log: $cache/replay.aarch64.log)"
    rm -f "$clip"
    filter_records <"$cache/replay.x86_64.log" >"$cache/replay.x86_64.jsonl"
    filter_records <"$cache/replay.aarch64.log" >"$cache/replay.aarch64.jsonl"
    commands=$(grep -c '"command"' "$cache/replay.aarch64.jsonl" || true)
    [ "$commands" -gt 0 ] || die "handd replay on aarch64 recognized no command (log: $cache/replay.aarch64.log)"
    compare_models "$cache/replay.x86_64.jsonl" "$cache/replay.aarch64.jsonl" replay || {
        diff "$cache/replay.x86_64.jsonl" "$cache/replay.aarch64.jsonl" | head -20 >&2
        die "handd replay differs between aarch64 and x86-64 (files in $cache)"
    }
    say "replay: $commands commands, $(grep -c '"dac"' "$cache/replay.aarch64.jsonl") dac writes"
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

# The test suite's architecture-dependent part (a documented subset: the whole suite takes hours under
# emulation here): the model runtime and features, the real PyAudio/ALSA capture stack (PyAudio is compiled
# from source on aarch64), the I2C framing, the config, the installer's platform checks, the unit checks,
# the selftest (one invoke of the default model). The dev venv has the installed packages and pytest only,
# no train extra (no TensorFlow under emulation), so this is also the check that those tests need nothing
# from it.
test_files=(
    tests/test_runtime.py tests/test_features.py tests/test_wavfile.py tests/test_whisper_features.py
    tests/test_capture.py tests/test_selftest.py tests/test_ltc2605.py tests/test_i2c_node.py
    tests/test_settings.py tests/test_platform.py tests/test_unit.py tests/test_systemd.py tests/test_synth.py
)
# Left out: the slow tests (-m 'not slow'), and test_classify.py, test_whisper_model.py and test_speaker.py,
# which run the float32 models (Whisper, GE2E) on every fixture clip: at about 25 s of emulated CPU per
# Whisper window that is hours here (test_runtime's every-model-on-the-oldest-runtime test alone is 64
# Whisper windows); the classify and float-model steps above compare those models with x86-64 on fewer
# clips instead, and the tests run natively in `make test`. Every other test file (the daemon and control
# end-to-end runs, the state machines, training, evaluation, the bench) is pure Python logic that does not
# depend on the architecture. Nothing inside the files above is deselected but the slow tests.

# The dev venv: the installed venv's packages (exactly what `make install` put there) through a .pth file,
# plus pytest, at the dev extra's version, installed with the installed venv's pip (no ensurepip, no handd
# wheel: the tests import /src). The subset needs nothing else from the dev extra (ruff, mypy, matplotlib
# and the rest are tools that do not run here, and each would cost minutes under emulation). Remade when
# pyproject.toml changes.
dev_venv() {
    local want pytest
    want="$(sha256sum "$src/pyproject.toml" | cut -c1-12)"
    if [ "$(cat "$root/opt/handd-dev/.pyproject" 2>/dev/null)" = "$want" ]; then
        say "dev venv: cached (/opt/handd-dev: /opt/handd's packages and pytest)"
        return
    fi
    pytest="$("$host_python" -c '
import sys, tomllib
extra = tomllib.load(open(sys.argv[1], "rb"))["project"]["optional-dependencies"]["dev"]
print(next(r for r in extra if r.split(">")[0].split("=")[0].strip() == "pytest"))' "$src/pyproject.toml")"
    say "dev venv: /opt/handd-dev with /opt/handd's packages and $pytest (log: $cache/dev-venv.log)"
    in_root /bin/sh -c "rm -rf /opt/handd-dev && python3 -m venv --without-pip /opt/handd-dev \
        && /opt/handd/bin/python -c 'import site; print(site.getsitepackages()[0])' \
            >/opt/handd-dev/lib/python3.11/site-packages/handd-installed.pth \
        && /opt/handd/bin/python -m pip --python /opt/handd-dev/bin/python install -q '$pytest'" \
        >"$cache/dev-venv.log" 2>&1 \
        || { tail -30 "$cache/dev-venv.log" >&2; die "the dev venv failed (log: $cache/dev-venv.log)"; }
    echo "$want" >"$root/opt/handd-dev/.pyproject"
}

run_tests() {
    say "pytest ${test_files[*]} (log: $cache/pytest.log)"
    if ! in_root /bin/sh -c "cd /src && PYTHONPATH=/src /opt/handd-dev/bin/python -m pytest -q -rs \
        -p no:cacheprovider -m 'not hardware and not slow' ${test_files[*]}" 2>&1 | tee "$cache/pytest.log"; then
        die "tests failed on aarch64 (log: $cache/pytest.log)"
    fi
}

summarize() {
    {
        echo "make test-aarch64 ($mode), $(date -u +%Y-%m-%dT%H:%MZ), $(getconf _NPROCESSORS_ONLN) cores"  # not nproc: it follows OMP_NUM_THREADS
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
step "classify, keyword models vs x86-64" classify_both
step "onnxruntime in the root" vad_runtime
step "speaker encoder, Silero VAD vs x86-64" float_models_both
step "replay 13 s vs x86-64" replay_both
if [ "$mode" = full ]; then
    step "dev venv (installed packages, pytest)" dev_venv
    step "tests (subset) on aarch64" run_tests
fi
current_step="summary"
summary+=("$(printf '%-40s %5d s' "total" "$(($(date +%s) - started_all))")")
summarize
