#!/usr/bin/env bash
# Install handd on the device (`sudo make install`), or remove it (`sudo make uninstall`).
#
#   scripts/install.sh install            the handd user and group, /opt/handd (a venv with the package),
#                                         /etc/handd/handd.yaml, the models, the systemd unit
#   scripts/install.sh uninstall [--purge]
#
# Environment:
#   DESTDIR                 install under this root instead of / (packaging, tests): no user is created and
#                           systemctl is not called; the venv's scripts are rewritten to run from $PREFIX
#   PREFIX                  where the venv goes (default /opt/handd)
#   PYTHON                  the interpreter for the venv (default python3; needs 3.11 or newer)
#   HANDD_INSTALL_PIP_ARGS  extra arguments for pip install of the wheel, e.g. "--no-deps --no-index" offline
#   HANDD_WHEEL             install this prebuilt handd wheel instead of building one from the checkout
#   HANDD_INSTALL_PIP       install with this interpreter's pip (pip --python) into a venv made without pip
#                           (faster: no ensurepip; the tests use it)
#   HANDD_BUILD_PYTHON      the interpreter that builds the wheel (default the new venv's; with build
#                           isolation pip fetches setuptools), HANDD_BUILD_ARGS its extra pip wheel arguments
#   HANDD_INSTALL_SYSTEM_SITE=1  create the venv with --system-site-packages (use the distro's numpy...)
#   HANDD_CONFIG            the config file to install (default etc/handd.yaml of this checkout)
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
python="${PYTHON:-python3}"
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
        say "created group i2c: /dev/i2c-* must be group i2c, e.g. apt install i2c-tools (its udev rule)"
    fi
}

install_venv() {
    "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
        || die "$python is $("$python" --version 2>&1); handd needs Python 3.11 or newer (set PYTHON=)"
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
    # shellcheck disable=SC2086
    if ! "${pip[@]}" install --quiet --disable-pip-version-check ${HANDD_INSTALL_PIP_ARGS:-} "$wheel"; then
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
        done
        say "installed ${#models[@]} model(s) to $share/models"
    else
        say "warning: no models/*.tflite in $src (make model); the daemon will not start without one"
    fi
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

install_unit() {
    install -d -m 0755 "$destdir$unit_dir"
    install -m 0644 "$src/systemd/handd.service" "$destdir$unit_dir/handd.service"
    say "installed $destdir$unit_dir/handd.service"
    if have_systemd; then
        systemctl daemon-reload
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

do_install() {
    need_root install
    create_user
    install_venv
    install_data
    install_config
    install_unit
    next_steps
}

do_uninstall() {
    local purge=0
    [ "${1:-}" = "--purge" ] && purge=1
    need_root uninstall
    if have_systemd && systemctl list-unit-files handd.service >/dev/null 2>&1; then
        systemctl disable --now handd.service 2>/dev/null || true
    fi
    rm -f "$destdir$unit_dir/handd.service"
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
    uninstall) shift; do_uninstall "$@" ;;
    *) echo "usage: $0 install | uninstall [--purge]   (DESTDIR=/path to stage)" >&2; exit 2 ;;
esac
