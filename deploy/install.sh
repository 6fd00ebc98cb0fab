#!/usr/bin/env bash
# Install the ranging service: system user, venv in /opt/ranging, config, systemd unit, udev rules.
#
#   sudo deploy/install.sh                 install (or update) on this machine
#   deploy/install.sh --dry-run            print what would be done, change nothing
#   deploy/install.sh --root /tmp/img      install into another root (an image being built);
#                                          no user is created there, no systemctl/udevadm is run
#   options: --no-venv (skip the venv / pip step), --python PYTHON (default python3)
#
# Idempotent: run it again after `git pull` to update. An existing /etc/ranging/ranging.toml is
# never overwritten: when the shipped default differs, it is installed next to it as
# ranging.toml.dist for you to compare.
set -euo pipefail

ROOT=/
DRY_RUN=0
WITH_VENV=1
PYTHON=python3
SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

while [[ $# -gt 0 ]]; do
    case "$1" in
        --dry-run) DRY_RUN=1 ;;
        --root) ROOT="${2:?--root needs a directory}"; shift ;;
        --root=*) ROOT="${1#--root=}" ;;
        --no-venv) WITH_VENV=0 ;;
        --python) PYTHON="${2:?--python needs an interpreter}"; shift ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

ROOT="${ROOT%/}"
PREFIX="$ROOT/opt/ranging"
ETC="$ROOT/etc/ranging"
UNIT_DIR="$ROOT/etc/systemd/system"
RULES_DIR="$ROOT/etc/udev/rules.d"
STATE="$ROOT/var/lib/ranging"
USER_NAME=ranging
ON_HOST=0
[[ -z "$ROOT" ]] && ON_HOST=1

run() {  # print, then run unless --dry-run
    echo "+ $*"
    if [[ $DRY_RUN -eq 0 ]]; then "$@"; fi
}

have_user() { id -u "$USER_NAME" >/dev/null 2>&1; }

owner_args() {  # -o/-g for install(1) when we can and the user exists
    if [[ $ON_HOST -eq 1 && $(id -u) -eq 0 ]] && have_user; then echo "-o root -g $USER_NAME"; fi
}

install_file() {  # install_file MODE SRC DEST: copy when missing or different
    local mode="$1" src="$2" dest="$3"
    if [[ -f "$dest" ]] && cmp -s "$src" "$dest"; then
        echo "= $dest (up to date)"
        return
    fi
    # shellcheck disable=SC2046
    run install -D -m "$mode" $(owner_args) "$src" "$dest"
}

install_config() {  # never overwrite the user's config
    local src="$1" dest="$2"
    if [[ ! -e "$dest" ]]; then
        install_file 0640 "$src" "$dest"
    elif cmp -s "$src" "$dest"; then
        echo "= $dest (up to date)"
    else
        echo "= $dest (kept: yours differs from the default; the default goes to $dest.dist)"
        install_file 0640 "$src" "$dest.dist"
    fi
}

echo "ranging install: from $SRC into ${ROOT:-/}$([[ $DRY_RUN -eq 1 ]] && echo ' (dry run)')"

# 1. the system user (on this machine only)
if [[ $ON_HOST -eq 1 ]]; then
    if have_user; then
        echo "= user $USER_NAME exists"
        for group in video dialout; do
            if getent group "$group" >/dev/null && ! id -nG "$USER_NAME" | tr ' ' '\n' | grep -qx "$group"; then
                run usermod -aG "$group" "$USER_NAME"
            fi
        done
    else
        groups=$(for g in video dialout; do getent group "$g" >/dev/null && printf '%s,' "$g"; done)
        run useradd --system --user-group --home-dir /var/lib/ranging --no-create-home \
            --shell /usr/sbin/nologin ${groups:+--groups "${groups%,}"} "$USER_NAME"
    fi
else
    echo "- user $USER_NAME: not created under --root (create it in the image: useradd --system $USER_NAME)"
fi

# 2. the program: a venv in /opt/ranging with this checkout installed
if [[ $WITH_VENV -eq 1 ]]; then
    if [[ ! -x "$PREFIX/venv/bin/python" ]]; then
        run "$PYTHON" -m venv "$PREFIX/venv"
    else
        echo "= $PREFIX/venv exists"
    fi
    run "$PREFIX/venv/bin/python" -m pip install --quiet --upgrade "$SRC"
else
    echo "- venv: skipped (--no-venv)"
fi
install_file 0644 "$SRC/deploy/README.md" "$PREFIX/share/README.md"

# 3. configuration (kept when edited), zenoh samples
install_config "$SRC/deploy/ranging.toml" "$ETC/ranging.toml"
for sample in "$SRC"/deploy/zenoh/*.json5; do
    install_config "$sample" "$ETC/zenoh/$(basename "$sample")"
done

# 4. state folders: tables and calibrations (the unit's StateDirectory= also creates them)
for dir in "$STATE" "$STATE/tables"; do
    if [[ -d "$dir" ]]; then echo "= $dir exists"; else run install -d -m 0750 "$dir"; fi
done
if [[ $ON_HOST -eq 1 && $(id -u) -eq 0 ]] && { have_user || [[ $DRY_RUN -eq 1 ]]; }; then
    run chown -R "$USER_NAME:$USER_NAME" "$STATE"
fi

# 5. systemd unit and udev rules
install_file 0644 "$SRC/deploy/ranging.service" "$UNIT_DIR/ranging.service"
install_file 0644 "$SRC/deploy/99-ranging-cameras.rules" "$RULES_DIR/99-ranging-cameras.rules"

if [[ $ON_HOST -eq 1 ]]; then
    if command -v systemctl >/dev/null && [[ -d /run/systemd/system ]]; then
        run systemctl daemon-reload
    fi
    if command -v udevadm >/dev/null; then
        run udevadm control --reload
        run udevadm trigger --subsystem-match=video4linux --subsystem-match=tty
    fi
    echo "next: edit $ETC/ranging.toml (robot_id, cameras, serial.url), then: systemctl enable --now ranging"
fi
echo "ranging install: done"
