#!/usr/bin/env bash
# Install handd on the device (`sudo make install`), or remove it (`sudo make uninstall`).
#
#   scripts/install.sh install            the handd user and group, /opt/handd (a venv with the package),
#                                         /etc/handd/handd.yaml, the models, the systemd unit
#   scripts/install.sh uninstall [--purge]
#   scripts/install.sh preflight          what install would find: JetPack release, Python, glibc and the
#                                         TFLite runtime it needs, systemd (changes nothing)
#
# Environment:
#   DESTDIR                 install under this root instead of / (packaging, tests): no user is created and
#                           systemctl is not called; the venv's scripts are rewritten to run from $PREFIX
#   PREFIX                  where the venv goes (default /opt/handd)
#   PYTHON                  the interpreter for the venv (default: the first of python3, python3.13,
#                           python3.12, python3.11 that is 3.11 or newer and has venv; else the apt line)
#   HANDD_INSTALL_PIP_ARGS  extra arguments for pip install of the wheel, e.g. "--no-deps --no-index" offline
#   HANDD_WHEEL             install this prebuilt handd wheel instead of building one from the checkout
#   HANDD_INSTALL_PIP       install with this interpreter's pip (pip --python) into a venv made without pip
#                           (faster: no ensurepip; the tests use it)
#   HANDD_BUILD_PYTHON      the interpreter that builds the wheel (default the new venv's; with build
#                           isolation pip fetches setuptools), HANDD_BUILD_ARGS its extra pip wheel arguments
#   HANDD_INSTALL_SYSTEM_SITE=1  create the venv with --system-site-packages (use the distro's numpy...)
#   HANDD_CONFIG            the config file to install (default etc/handd.yaml of this checkout)
#   HANDD_TEGRA_RELEASE, HANDD_OS_RELEASE  read these instead of /etc/nv_tegra_release, /etc/os-release (tests)
#   HANDD_ALLOW_UNSUPPORTED=1  install on JetPack 4 anyway
#
# The config is never overwritten once edited: a changed upstream config goes beside it as handd.yaml.new.
# /etc/handd/handd.yaml.dist is the config as last installed (`diff` it against handd.yaml to see the edits).
# `uninstall` removes the venv, the unit, and the config only if it was never edited; it keeps an edited
# config, the state directory /var/lib/handd and the handd user and group (a technician's membership in the
# group survives a reinstall). `uninstall --purge` removes those too.
set -euo pipefail

src="$(cd "$(dirname "$0")/.." && pwd)"
destdir="${DESTDIR:-}"
destdir="${destdir%/}"
prefix="${PREFIX:-/opt/handd}"
python="${PYTHON:-}"
tegra_release="${HANDD_TEGRA_RELEASE:-/etc/nv_tegra_release}"
os_release="${HANDD_OS_RELEASE:-/etc/os-release}"
# The TFLite runtime by glibc (the same numbers as handd/listen/runtime.py): ai-edge-litert after 2.0.3
# needs GLIBC_2.34, which JetPack 5 (Ubuntu 20.04, glibc 2.31) lacks, though pip installs it there.
oldest_litert="2.0.3"
litert_needs_glibc="2.34"
config_src="${HANDD_CONFIG:-$src/etc/handd.yaml}"
unit_dir="/etc/systemd/system"
share="$prefix/share/handd"

root="$destdir$prefix"
etc="$destdir/etc/handd"
# The config as last installed: tells an edited handd.yaml apart, and `diff` shows the edits.
dist_config="$etc/handd.yaml.dist"

say() { echo "install: $*"; }
die() { echo "install: error: $*" >&2; exit 1; }

need_root() {
    if [ -z "$destdir" ] && [ "$(id -u)" -ne 0 ]; then
        die "run as root on the device (sudo make $1), or set DESTDIR to stage into a directory"
    fi
}

# --- the support matrix (docs/INSTALL.md): JetPack 6 and 5 supported, 4 not -----------------------------

os_field() { { sed -n "s/^$1=\"\{0,1\}\([^\"]*\)\"\{0,1\}$/\1/p" "$os_release" 2>/dev/null || true; } | head -1; }

# L4T release -> JetPack: R36 = JetPack 6 (Orin), R35 = JetPack 5 (Xavier, Orin), R32 = JetPack 4 (Nano, TX2).
jetpack() {
    local l4t
    [ -r "$tegra_release" ] || return 0
    l4t="$(sed -n 's/^# R\([0-9]*\).*/\1/p' "$tegra_release" | head -1)"
    case "$l4t" in
        36) echo 6 ;;
        35) echo 5 ;;
        32) echo 4 ;;
        *) echo "unknown (L4T R$l4t)" ;;
    esac
}

version_lt() { [ "$1" != "$2" ] && [ "$(printf '%s\n%s\n' "$1" "$2" | sort -V | head -1)" = "$1" ]; }

glibc_version() { { getconf GNU_LIBC_VERSION 2>/dev/null || true; } | awk '{print $2}'; }

# The pip requirement that pins the TFLite runtime on this system ("" where the newest one loads).
litert_requirement() {
    local glibc
    glibc="$(glibc_version)"
    if [ -n "$glibc" ] && version_lt "$glibc" "$litert_needs_glibc"; then
        echo "ai-edge-litert==$oldest_litert"
    fi
}

# The exact apt line for Python 3.11 on this release.
python_apt_line() {
    local packages="python3.11 python3.11-venv python3.11-dev"
    case "$(os_field ID) $(os_field VERSION_ID)" in
        "ubuntu 22.04")  # JetPack 6: python3.11 is in universe
            echo "sudo add-apt-repository -y universe && sudo apt-get update && sudo apt-get install -y $packages" ;;
        "ubuntu 20.04")  # JetPack 5: not in Ubuntu 20.04; the deadsnakes PPA has it
            echo "sudo add-apt-repository -y ppa:deadsnakes/ppa && sudo apt-get update && sudo apt-get install -y $packages" ;;
        *) echo "sudo apt-get install -y $packages" ;;
    esac
}

# An interpreter that is 3.11 or newer and can make a venv with pip (Ubuntu splits venv/ensurepip off).
python_usable() {
    command -v "$1" >/dev/null 2>&1 || return 1
    if [ -n "${HANDD_INSTALL_PIP:-}" ]; then
        "$1" -c 'import sys, venv; sys.exit(sys.version_info < (3, 11))' 2>/dev/null
    else
        "$1" -c 'import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 11))' 2>/dev/null
    fi
}

find_python() {
    local candidate
    if [ -n "$python" ]; then
        python_usable "$python" && return 0
        die "PYTHON=$python is not Python 3.11 or newer with venv ($("$python" --version 2>&1 || echo 'not found')); install it: $(python_apt_line)"
    fi
    for candidate in python3 python3.13 python3.12 python3.11; do
        if python_usable "$candidate"; then
            python="$candidate"
            return 0
        fi
    done
    die "no Python 3.11 or newer with venv here ($(python3 --version 2>&1 || echo 'no python3')); install it: $(python_apt_line)"
}

# JetPack 4 stops here; every supported release says what it means for handd.
check_platform() {
    local jp glibc systemd_version
    jp="$(jetpack)"
    glibc="$(glibc_version)"
    systemd_version="$({ systemctl --version 2>/dev/null || true; } | sed -n 's/^systemd \([0-9]*\).*/\1/p')"
    say "platform: $(os_field PRETTY_NAME || true)${jp:+, JetPack $jp}, $(uname -m), glibc ${glibc:-unknown}, systemd ${systemd_version:-none}"
    case "$jp" in
        4)
            if [ "${HANDD_ALLOW_UNSUPPORTED:-0}" != 1 ]; then
                die "JetPack 4 (L4T R32, Ubuntu 18.04: Nano, TX2) is not supported: no Python 3.11 and no TFLite runtime for it. Use JetPack 5 or 6 (docs/INSTALL.md, support matrix); HANDD_ALLOW_UNSUPPORTED=1 tries anyway"
            fi
            say "warning: JetPack 4 is not supported (HANDD_ALLOW_UNSUPPORTED=1)" ;;
        "unknown"*) say "warning: JetPack release $jp is not in the support matrix (docs/INSTALL.md)" ;;
    esac
    local pin
    pin="$(litert_requirement)"
    if [ -n "$pin" ]; then
        say "glibc $glibc is older than $litert_needs_glibc: installing $pin (newer ai-edge-litert needs GLIBC_$litert_needs_glibc)"
    fi
    # JetPack 5 has systemd 245: the unit's PrivateIPC= (systemd 248) and ProtectProc= (247) are ignored there.
    if [ -n "$systemd_version" ] && [ "$systemd_version" -lt 248 ]; then
        local ignored="PrivateIPC="
        [ "$systemd_version" -lt 247 ] && ignored="PrivateIPC= and ProtectProc="
        say "systemd $systemd_version ignores the unit's $ignored (newer than it); the rest of the sandbox holds"
    fi
}

have_systemd() {
    [ -z "$destdir" ] && command -v systemctl >/dev/null && [ -d /run/systemd/system ]
}

create_user() {
    if [ -n "$destdir" ]; then
        say "DESTDIR set: not creating the handd user and group (the device's install does)"
        return
    fi
    getent group handd >/dev/null || { groupadd --system handd && say "created group handd"; }
    if ! getent passwd handd >/dev/null; then
        useradd --system --gid handd --no-create-home --home-dir /var/lib/handd \
            --shell /usr/sbin/nologin --comment "handd prosthetic hand daemon" handd
        say "created user handd"
    fi
    # The unit's SupplementaryGroups=audio i2c need both groups to exist. JetPack has them; plain Ubuntu
    # gets i2c (and its udev rule for /dev/i2c-*) from the i2c-tools package.
    getent group audio >/dev/null || { groupadd --system audio && say "created group audio"; }
    if ! getent group i2c >/dev/null; then
        groupadd --system i2c
        say "created group i2c (the udev rule below gives it /dev/i2c-*)"
    fi
}

install_venv() {
    find_python
    local venv_args=() pip=("$root/bin/pip")
    [ "${HANDD_INSTALL_SYSTEM_SITE:-0}" = 1 ] && venv_args+=(--system-site-packages)
    if [ -n "${HANDD_INSTALL_PIP:-}" ]; then
        venv_args+=(--without-pip)
        pip=("$HANDD_INSTALL_PIP" -m pip --python "$root/bin/python")
    fi
    if [ -e "$root" ]; then
        say "replacing $root"
        rm -rf "$root"
    fi
    say "creating the venv $root ($("$python" --version 2>&1))"
    mkdir -p "$(dirname "$root")"
    "$python" -m venv "${venv_args[@]}" "$root"

    local wheel="${HANDD_WHEEL:-}" stage=""
    if [ -z "$wheel" ]; then
        # Build from a clean copy: the checkout may be read-only, and an in-tree build leaves build/ behind.
        stage="$(mktemp -d)"
        mkdir "$stage/src"
        cp "$src/pyproject.toml" "$stage/src/"
        [ -f "$src/README.md" ] && cp "$src/README.md" "$stage/src/"
        tar -C "$src" --exclude=__pycache__ --exclude='*.pyc' -cf - handd | tar -C "$stage/src" -xf -
        # The extra arguments are meant to split into words.
        # shellcheck disable=SC2086
        if ! "${HANDD_BUILD_PYTHON:-${HANDD_INSTALL_PIP:-$root/bin/python}}" -m pip wheel --quiet --disable-pip-version-check \
            --no-deps ${HANDD_BUILD_ARGS:-} -w "$stage/dist" "$stage/src"; then
            rm -rf "$stage"
            die "could not build the handd wheel"
        fi
        wheel="$(ls "$stage"/dist/handd-*.whl)"
    fi
    local pin
    pin="$(litert_requirement)"
    # shellcheck disable=SC2086
    if ! "${pip[@]}" install --quiet --disable-pip-version-check ${HANDD_INSTALL_PIP_ARGS:-} "$wheel" ${pin:+"$pin"}; then
        [ -n "$stage" ] && rm -rf "$stage"
        die "pip could not install handd into $root"
    fi
    [ -n "$stage" ] && rm -rf "$stage"
    "$root/bin/python" -c 'import handd.cli, handd.ops.ctl' || die "the installed package does not import"

    if [ -n "$destdir" ]; then
        # A venv records its own path in its scripts: make them name $prefix, where they will run.
        grep -rlI --null -F "$root" "$root/bin" "$root/pyvenv.cfg" 2>/dev/null \
            | xargs -0 -r sed -i "s|$root|$prefix|g"
    fi
    mkdir -p "$destdir/usr/local/bin"
    ln -sf "$prefix/bin/handctl" "$destdir/usr/local/bin/handctl"
}

install_data() {
    mkdir -p "$destdir$share/models" "$destdir$prefix/share/doc/handd"
    local models=("$src"/models/*.tflite)
    if [ -e "${models[0]}" ]; then
        for model in "${models[@]}"; do
            install -m 0644 "$model" "$destdir$share/models/"
            [ -f "${model%.tflite}.json" ] && install -m 0644 "${model%.tflite}.json" "$destdir$share/models/"
            # the enrollment calibration bank (docs/ENROLL.md), where the model has one
            if [ -f "${model%.tflite}.bank.npz" ]; then
                install -m 0644 "${model%.tflite}.bank.npz" "$destdir$share/models/"
            fi
        done
        say "installed ${#models[@]} model(s) to $share/models"
    else
        say "warning: no models/*.tflite in $src (make model); the daemon will not start without one"
    fi
    # The trigger's Silero VAD (trigger.vad: silero; handd/listen/vad.py looks here when installed).
    local onnx
    for onnx in "$src"/models/*.onnx "$src"/models/*.LICENSE; do
        [ -f "$onnx" ] && install -m 0644 "$onnx" "$destdir$share/models/"
    done
    [ -f "$src/docs/INSTALL.md" ] && install -m 0644 "$src/docs/INSTALL.md" "$destdir$prefix/share/doc/handd/"
    return 0
}

install_config() {
    [ -f "$config_src" ] || die "no config to install at $config_src (set HANDD_CONFIG=)"
    install -d -m 0755 "$etc"
    local target="$etc/handd.yaml"
    if [ ! -e "$target" ] || { [ -f "$dist_config" ] && cmp -s "$target" "$dist_config"; }; then
        install -m 0644 "$config_src" "$target"
        rm -f "$target.new"
        say "installed $target"
    elif cmp -s "$target" "$config_src"; then
        say "$target is up to date"
    else
        install -m 0644 "$config_src" "$target.new"
        say "kept your edited $target; the new default is $target.new: compare them (diff) and merge"
    fi
    install -m 0644 "$config_src" "$dist_config"
}

# actuator.i2c_bus of the installed config, read by the installed package (the config's own rules). A
# staging install without dependencies (--no-deps, the tests) asks the interpreter that built the wheel.
configured_bus() {
    local code='import sys; from handd.config import load_config; print(load_config(sys.argv[1]).actuator.i2c_bus)'
    "$root/bin/python" -c "$code" "$etc/handd.yaml" 2>/dev/null && return 0
    local builder="${HANDD_BUILD_PYTHON:-${HANDD_INSTALL_PIP:-}}"
    [ -n "$builder" ] && PYTHONPATH="$src" "$builder" -c "$code" "$etc/handd.yaml"
}

install_unit() {
    local bus name
    bus="$(configured_bus)" || die "cannot read actuator.i2c_bus from $etc/handd.yaml (fix the config, run again)"
    install -d -m 0755 "$destdir$unit_dir"
    install -m 0644 "$src/systemd/handd.service" "$destdir$unit_dir/handd.service"
    # The selftest: the daemon's own sandbox running `handd selftest` (docs/INSTALL.md, first boot).
    "$root/bin/python" -m handd.ops.unit selftest-unit "$src/systemd/handd.service" \
        >"$destdir$unit_dir/handd-selftest.service"
    chmod 0644 "$destdir$unit_dir/handd-selftest.service"
    # The I2C node follows the config: DeviceAllow= for exactly /dev/i2c-<actuator.i2c_bus>.
    for name in handd handd-selftest; do
        install -d -m 0755 "$destdir$unit_dir/$name.service.d"
        "$root/bin/python" -m handd.ops.unit i2c-drop-in "$bus" /etc/handd/handd.yaml \
            >"$destdir$unit_dir/$name.service.d/i2c-bus.conf"
        chmod 0644 "$destdir$unit_dir/$name.service.d/i2c-bus.conf"
    done
    say "installed $destdir$unit_dir/handd.service and handd-selftest.service; the unit allows /dev/i2c-$bus (handd.service.d/i2c-bus.conf)"
    if have_systemd; then
        systemctl daemon-reload
    fi
}

# /dev/i2c-* to group i2c, mode 0660, when no installed rule does it yet (i2c-tools' 60-i2c-tools.rules
# does on plain Ubuntu; JetPack's own rules may).
udev_rule="/etc/udev/rules.d/60-handd-i2c.rules"

install_udev_rule() {
    local existing
    existing="$(grep -lsE 'GROUP="i2c"' "$destdir"/etc/udev/rules.d/*.rules "$destdir"/lib/udev/rules.d/*.rules \
        "$destdir"/usr/lib/udev/rules.d/*.rules 2>/dev/null | grep -v "/60-handd-i2c.rules$" | head -1 || true)"
    if [ -n "$existing" ]; then
        say "udev: ${existing#"$destdir"} already gives I2C nodes to group i2c"
    else
        install -d -m 0755 "$destdir/etc/udev/rules.d"
        cat >"$destdir$udev_rule" <<'EOF'
# Installed by handd's scripts/install.sh because no udev rule gave /dev/i2c-* to group i2c (as i2c-tools'
# 60-i2c-tools.rules does). handd runs as user handd in group i2c. Removed by `make uninstall`.
SUBSYSTEM=="i2c-dev", KERNEL=="i2c-[0-9]*", GROUP="i2c", MODE="0660"
EOF
        say "installed $udev_rule: /dev/i2c-* group i2c, mode 0660"
        if [ -z "$destdir" ] && command -v udevadm >/dev/null && [ -d /run/udev ]; then
            udevadm control --reload-rules && udevadm trigger --subsystem-match=i2c-dev --action=add || true
        fi
    fi
    # i2c-dev makes the nodes; the unit resolves DeviceAllow=/dev/i2c-N at start, so load it at every boot.
    if ! grep -qsx 'i2c[-_]dev' "$destdir"/etc/modules-load.d/*.conf "$destdir"/etc/modules 2>/dev/null; then
        install -d -m 0755 "$destdir/etc/modules-load.d"
        echo i2c-dev >"$destdir/etc/modules-load.d/handd-i2c-dev.conf"
        say "installed /etc/modules-load.d/handd-i2c-dev.conf (loads i2c-dev at every boot)"
    fi
}

# The configured bus's node, as the service's user will meet it.
check_i2c_node() {
    local bus node group mode
    bus="$(configured_bus)" || return 0
    node="/dev/i2c-$bus"
    if [ -n "$destdir" ]; then
        say "DESTDIR set: not checking $node (the device's install does)"
        return
    fi
    if [ ! -e "$node" ]; then
        say "warning: $node does not exist yet: sudo modprobe i2c-dev; buses here: $(ls /dev/i2c-* 2>/dev/null | tr '\n' ' ' | grep . || echo 'none ')(pins 3/5: Orin 7, Xavier 8; docs/INSTALL.md step 2)"
        return
    fi
    group="$(stat -c %G "$node")"
    mode="$(stat -c %a "$node")"
    if [ "$group" != i2c ] || [ $((8#$mode & 8#060)) -ne $((8#060)) ]; then
        say "warning: $node is group $group, mode $mode; handd (user handd, group i2c) needs group i2c and mode 0660: sudo udevadm trigger --subsystem-match=i2c-dev (or reboot), then ls -l $node"
    else
        say "$node: group i2c, mode $mode: handd can open it"
    fi
}

next_steps() {
    cat <<EOF

handd is installed in $prefix. Next:
  sudoedit /etc/handd/handd.yaml            # microphone, I2C bus, channels (see docs/INSTALL.md)
  sudo systemctl daemon-reload
  sudo systemctl enable --now handd
  sudo usermod -aG handd \$USER              # then log in again, to use handctl without sudo
  handctl status
  journalctl -u handd -f                     # the daemon's records
EOF
}

do_preflight() {
    check_platform
    find_python
    say "python: $(command -v "$python") ($("$python" --version 2>&1))"
    say "TFLite runtime: $(litert_requirement | grep . || echo 'ai-edge-litert (the newest)')"
}

do_install() {
    need_root install
    check_platform
    create_user
    install_venv
    install_data
    install_config
    install_unit
    install_udev_rule
    check_i2c_node
    next_steps
}

do_uninstall() {
    local purge=0
    [ "${1:-}" = "--purge" ] && purge=1
    need_root uninstall
    if have_systemd && systemctl list-unit-files handd.service >/dev/null 2>&1; then
        systemctl disable --now handd.service 2>/dev/null || true
    fi
    rm -f "$destdir$unit_dir/handd.service" "$destdir$unit_dir/handd-selftest.service"
    rm -f "$destdir$unit_dir/handd.service.d/i2c-bus.conf" "$destdir$unit_dir/handd-selftest.service.d/i2c-bus.conf"
    rmdir "$destdir$unit_dir/handd.service.d" "$destdir$unit_dir/handd-selftest.service.d" 2>/dev/null || true
    rm -f "$destdir$udev_rule" "$destdir/etc/modules-load.d/handd-i2c-dev.conf"
    if have_systemd; then
        systemctl daemon-reload
    fi
    local target="$etc/handd.yaml"
    if [ -f "$target" ] && [ "$purge" = 0 ] && ! { [ -f "$dist_config" ] && cmp -s "$target" "$dist_config"; }; then
        say "kept your edited $target (uninstall --purge removes it)"
    else
        rm -f "$target"
    fi
    rm -f "$target.new" "$dist_config"
    rmdir "$etc" 2>/dev/null || true
    if [ -L "$destdir/usr/local/bin/handctl" ]; then
        rm -f "$destdir/usr/local/bin/handctl"
    fi
    rm -rf "$root"
    say "removed $destdir$prefix and $destdir$unit_dir/handd.service"
    if [ "$purge" = 1 ]; then
        rm -rf "$destdir/var/lib/handd"
        if [ -z "$destdir" ]; then
            getent passwd handd >/dev/null && userdel handd
            getent group handd >/dev/null && groupdel handd
            say "removed /var/lib/handd and the handd user and group"
        fi
    else
        say "kept /var/lib/handd and the handd user and group (uninstall --purge removes them)"
    fi
}

case "${1:-}" in
    install) do_install ;;
    preflight) do_preflight ;;
    uninstall) shift; do_uninstall "$@" ;;
    *) echo "usage: $0 install | uninstall [--purge] | preflight   (DESTDIR=/path to stage)" >&2; exit 2 ;;
esac
