#!/usr/bin/env bash
# Install the ranging service: system user, venv in /opt/ranging, config, systemd unit, udev rules,
# and `ranging` on PATH (/usr/local/bin/ranging -> /opt/ranging/venv/bin/ranging).
#
#   sudo deploy/install.sh                 install (or update) on this machine
#   deploy/install.sh --dry-run            print what would be done, change nothing
#   deploy/install.sh --root /tmp/img      install into another root (an image being built);
#                                          no user is created there, no systemctl/udevadm is run
#   options: --no-venv (skip the venv / pip step), --python PYTHON (default python3)
#
# Prerequisites are checked first (python3 >= 3.11 with its venv module, root on this machine,
# the tools used below); when one is missing nothing is changed (exit 1).
# Idempotent: run it again after `git pull` to update. A file you edited (ranging.toml, the udev
# rules, the unit, the zenoh samples) is never overwritten: the new default goes next to it as
# <name>.dist for you to compare. A file you did not edit is updated.
# Architectures: x86_64 (tested), aarch64 (checked emulated: make arm64-check); armv7l: PyPI has no
# wheels of numpy, numba, opencv or msgpack for it (see deploy/README.md).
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
        -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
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
BIN_LINK="$ROOT/usr/local/bin/ranging"
LINK_TARGET=/opt/ranging/venv/bin/ranging   # as seen from inside the root
# sha256 of each file as this script installed it: tells an edited file from an old default
MANIFEST="$PREFIX/share/installed.sha256"
USER_NAME=ranging
ON_HOST=0
[[ -z "$ROOT" ]] && ON_HOST=1

# -- 0. prerequisites: checked before anything is changed --------------------------------------
problems=()
for tool in install cmp sha256sum ln readlink mktemp; do
    command -v "$tool" >/dev/null || problems+=("the command '$tool' is missing (coreutils/diffutils)")
done
if [[ $ON_HOST -eq 1 ]]; then
    if [[ $DRY_RUN -eq 0 && $(id -u) -ne 0 ]]; then
        problems+=("run it as root on this machine: sudo $0 (or --dry-run to see what it would do, --root DIR for an image)")
    fi
    for tool in useradd usermod getent; do
        command -v "$tool" >/dev/null || problems+=("the command '$tool' is missing (passwd package)")
    done
fi
if [[ $WITH_VENV -eq 1 ]]; then
    if ! command -v "$PYTHON" >/dev/null; then
        problems+=("$PYTHON not found: install Python >= 3.11 (Debian/Ubuntu/Raspberry Pi OS: sudo apt install python3 python3-venv), or pass --python")
    elif ! "$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
        problems+=("$PYTHON is $("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null || echo '?'), ranging needs >= 3.11: pass --python python3.11 (or newer)")
    elif ! "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null; then
        problems+=("$PYTHON has no venv module (with ensurepip): sudo apt install python3-venv (Debian/Ubuntu/Raspberry Pi OS)")
    fi
fi
if [[ ${#problems[@]} -gt 0 ]]; then
    for problem in "${problems[@]}"; do echo "install.sh: prerequisite missing: $problem" >&2; done
    echo "install.sh: nothing was changed" >&2
    exit 1
fi
ARCH="$(uname -m)"
case "$ARCH" in
    x86_64) ;;
    aarch64|arm64) echo "note: $ARCH is checked emulated (make arm64-check), not on a board; see $SRC/deploy/README.md" ;;
    armv7l) echo "warning: 32-bit ARM: PyPI has no armv7l wheels of numpy, numba/llvmlite, opencv-python-headless or msgpack; pip takes them from piwheels (Raspberry Pi OS) or builds them (long; see $SRC/deploy/README.md). A 64-bit OS (aarch64) is the checked way" >&2 ;;
    *) echo "warning: $ARCH is not a supported architecture (x86_64, aarch64): pip may have to build numba/llvmlite, opencv or eclipse-zenoh from source" >&2 ;;
esac

run() {  # print, then run unless --dry-run
    echo "+ $*"
    if [[ $DRY_RUN -eq 0 ]]; then "$@"; fi
}

have_user() { id -u "$USER_NAME" >/dev/null 2>&1; }

owner_args() {  # -o/-g for install(1) when we can and the user exists
    if [[ $ON_HOST -eq 1 && $(id -u) -eq 0 ]] && have_user; then echo "-o root -g $USER_NAME"; fi
}

hash_of() { sha256sum < "$1" | cut -d' ' -f1; }

declare -A INSTALLED=()   # path inside the root -> sha256 of the default installed there
if [[ -f "$MANIFEST" ]]; then
    while read -r sum path; do [[ -n "$path" ]] && INSTALLED["$path"]="$sum"; done < "$MANIFEST"
fi
declare -A RECORD=()      # what the manifest says after this run

install_file() {  # install_file MODE SRC DEST: copy when missing or different
    local mode="$1" src="$2" dest="$3"
    if [[ -f "$dest" ]] && cmp -s "$src" "$dest"; then
        echo "= $dest (up to date)"
        return
    fi
    # shellcheck disable=SC2046
    run install -D -m "$mode" $(owner_args) "$src" "$dest"
}

KEPT=()
install_kept() {  # install_kept MODE SRC DEST: never overwrite a file the user edited
    local mode="$1" src="$2" dest="$3"
    local rel="${dest#"$ROOT"}" new
    new="$(hash_of "$src")"
    if [[ ! -e "$dest" ]] || cmp -s "$src" "$dest"; then
        install_file "$mode" "$src" "$dest"
        RECORD["$rel"]="$new"
        return
    fi
    local had="${INSTALLED[$rel]:-}"
    if [[ -n "$had" && "$(hash_of "$dest")" == "$had" ]]; then
        echo "~ $dest (not edited since it was installed: updated to the new default)"
        install_file "$mode" "$src" "$dest"
        RECORD["$rel"]="$new"
    else
        echo "= $dest (kept: yours differs from the default; the default goes to $dest.dist)"
        install_file "$mode" "$src" "$dest.dist"
        KEPT+=("$dest")
        [[ -n "$had" ]] && RECORD["$rel"]="$had"
    fi
    return 0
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

# 2. the program: a venv in /opt/ranging with this checkout installed, `ranging` on PATH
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
if [[ -L "$BIN_LINK" && "$(readlink "$BIN_LINK")" == "$LINK_TARGET" ]]; then
    echo "= $BIN_LINK -> $LINK_TARGET (up to date)"
elif [[ -e "$BIN_LINK" || -L "$BIN_LINK" ]]; then
    echo "= $BIN_LINK (kept: it is not our link; run $LINK_TARGET directly)"
else
    run install -d -m 0755 "$(dirname "$BIN_LINK")"
    run ln -s "$LINK_TARGET" "$BIN_LINK"
fi

# 3. configuration and zenoh samples (kept when edited)
install_kept 0640 "$SRC/deploy/ranging.toml" "$ETC/ranging.toml"
for sample in "$SRC"/deploy/zenoh/*.json5; do
    install_kept 0640 "$sample" "$ETC/zenoh/$(basename "$sample")"
done

# 4. state folders: tables and calibrations (the unit's StateDirectory= also creates them)
for dir in "$STATE" "$STATE/tables"; do
    if [[ -d "$dir" ]]; then echo "= $dir exists"; else run install -d -m 0750 "$dir"; fi
done
if [[ $ON_HOST -eq 1 && $(id -u) -eq 0 ]] && { have_user || [[ $DRY_RUN -eq 1 ]]; }; then
    run chown -R "$USER_NAME:$USER_NAME" "$STATE"
fi

# 5. systemd unit and udev rules (kept when edited: the rules need your cameras' USB ports)
install_kept 0644 "$SRC/deploy/ranging.service" "$UNIT_DIR/ranging.service"
install_kept 0644 "$SRC/deploy/99-ranging-cameras.rules" "$RULES_DIR/99-ranging-cameras.rules"

# 6. what was installed, to tell an edited file from an old default next time
manifest_tmp="$(mktemp)"
trap 'rm -f "$manifest_tmp"' EXIT
for rel in "${!RECORD[@]}"; do printf '%s  %s\n' "${RECORD[$rel]}" "$rel"; done | sort -k2 > "$manifest_tmp"
install_file 0644 "$manifest_tmp" "$MANIFEST"

if [[ $ON_HOST -eq 1 ]]; then
    if command -v systemctl >/dev/null && [[ -d /run/systemd/system ]]; then
        run systemctl daemon-reload
    fi
    if command -v udevadm >/dev/null; then
        run udevadm control --reload
        run udevadm trigger --subsystem-match=video4linux --subsystem-match=tty
    fi
fi
for kept in ${KEPT[@]+"${KEPT[@]}"}; do
    echo "kept your $kept: compare with the new default: diff $kept $kept.dist"
done

cat <<EOF
ranging install: done. Next, in this order (details: /opt/ranging/share/README.md):
  1. cameras   put each camera's ID_PATH into /etc/udev/rules.d/99-ranging-cameras.rules, then
               sudo udevadm control --reload && sudo udevadm trigger; ls -l /dev/ranging/
  2. calibrate sudo systemctl stop ranging   (a running service holds the cameras), then as yourself:
               mkdir -p ~/ranging && ranging calibrate stereo --left v4l2:/dev/ranging/left \\
                   --right v4l2:/dev/ranging/right --width 320 --height 240 --board 7x6 --square 6.05 \\
                   --out ~/ranging/rig.yaml        (--square in cm)
  3. table     ranging table build PHOTO --ribbon scale2 --calibration ~/ranging/rig.yaml \\
                   --camera-id left --out ~/ranging/left_320x240.npz
               sudo install -o $USER_NAME -g $USER_NAME -m 0640 ~/ranging/rig.yaml /var/lib/ranging/
               sudo install -o $USER_NAME -g $USER_NAME -m 0640 ~/ranging/left_320x240.npz /var/lib/ranging/tables/
  4. configure sudoedit /etc/ranging/ranging.toml: robot_id, serial.url,
               calibration = "/var/lib/ranging/rig.yaml", table = "/var/lib/ranging/tables/left_320x240.npz"
  5. enable    sudo systemctl enable --now ranging; systemctl status ranging
               from any machine: ranging listen --robot robot1 --connect tcp/<this robot>:7447
EOF
