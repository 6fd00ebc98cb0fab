#!/usr/bin/env bash
# The aarch64 check (issue 20): the project on 64-bit ARM, emulated on this machine.
#
#   deploy/arm64/check.sh            # or: make arm64-check
#
# 1. builds an arm64 Debian root (cached in ${XDG_CACHE_HOME:-~/.cache}/ranging/arm64-root):
#    `debootstrap --foreign --arch=arm64`, then the second stage under `proot -q qemu-aarch64-static`
#    (user-mode emulation, no binfmt_misc, no chroot privileges needed);
# 2. copies this checkout into it (/root/ranging) and installs it the way the README says
#    (`make venv`: python3 -m venv .venv, pip install -e '.[test]'; wheels from PyPI);
# 3. runs there: `ranging evaluate --windows 13 tests/data/middlebury` (its figures compared with the same command on
#    this host), `ranging serve --demo` for 60 s watched by `ranging listen` (objects must arrive),
#    and the matcher's and the wire formats' unit tests.
#
# Emulated: this checks that everything works on aarch64 (wheels, numba's code generation,
# Zenoh, the pty, the results), not how fast it runs on a real board.
#
# Needs on the host: debootstrap, proot, qemu-user-static (Debian/Ubuntu packages; installed with
# apt-get when missing and run as root), network access to deb.debian.org and PyPI, ~2 GB of disk.
# Environment: ARM64_ROOT (the root's directory), ARM64_SUITE (Debian suite, default bookworm),
# ARM64_MIRROR, HOST_PYTHON (the host interpreter for the reference `evaluate`; default
# .venv/bin/python, made with `make venv` when missing), DEMO_SECONDS (default 60).
# Exit 0 when every step passed; otherwise 1 with the failing step named.
set -uo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
CACHE="${XDG_CACHE_HOME:-$HOME/.cache}/ranging"
ROOT="${ARM64_ROOT:-$CACHE/arm64-root}"
SUITE="${ARM64_SUITE:-bookworm}"
MIRROR="${ARM64_MIRROR:-http://deb.debian.org/debian}"
DEMO_SECONDS="${DEMO_SECONDS:-60}"
QEMU=qemu-aarch64-static
GUEST_PACKAGES=python3,python3-venv,make,ca-certificates
GUEST_DIR=/root/ranging
LOG_DIR="$CACHE/arm64-logs"
T0=$(date +%s)

step() { printf '\n[arm64-check %4ds] %s\n' "$(($(date +%s) - T0))" "$*"; }
fail() {
    printf '\n[arm64-check] FAILED: %s\n' "$*" >&2
    exit 1
}

# Run a command in the arm64 root: emulated, fake root (-0), the host's /dev, /proc, /sys and
# name resolution; a clean environment so nothing of the host's Python leaks in. MAKEFLAGS: under
# proot 5.1 + qemu-user, make's own direct exec (posix_spawn) of a symlinked program (the venv's
# python, gcc) fails with ENOENT while /bin/sh's works, so make runs each recipe through the shell
# (.ONESHELL, -e: stops at the first failing line, as make does). `ls`/`stat` fail there too
# (proot 5.1 does not translate statx); Python, pip and gcc do not use it.
# The host's CA bundle replaces the root's (and pip is pointed at it): a network whose TLS goes
# through a local CA works in the root as it does on the host.
HOST_CA=/etc/ssl/certs/ca-certificates.crt
CA_BIND=()
CA_ENV=()
if [ -r "$HOST_CA" ]; then
    CA_BIND=(-b "$HOST_CA")
    CA_ENV=(PIP_CERT="$HOST_CA" SSL_CERT_FILE="$HOST_CA")
fi
guest() {
    proot -0 -q "$QEMU" -r "$ROOT" -b /dev -b /proc -b /sys -b /etc/resolv.conf -b /etc/hosts "${CA_BIND[@]}" -w /root \
        /usr/bin/env -i HOME=/root LANG=C.UTF-8 TERM=dumb "${CA_ENV[@]}" \
        PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        NUMBA_CACHE_DIR=/root/.cache/numba "MAKEFLAGS=--eval=.ONESHELL: .SHELLFLAGS=-ec" "$@"
}

# Run a command with its output in LOG, printing the log's last line every minute meanwhile.
watch_run() {
    local log=$1 t=0 pid
    shift
    "$@" >"$log" 2>&1 &
    pid=$!
    while kill -0 $pid 2>/dev/null; do
        sleep 5
        t=$((t + 5))
        [ $((t % 60)) = 0 ] && printf '  ... %d min: %s\n' $((t / 60)) "$(tail -n 1 "$log" | cut -c1-110)"
    done
    wait $pid
}

# -- 0. the host's tools ----------------------------------------------------------------------
step "host tools: debootstrap, proot, $QEMU"
missing=()
command -v debootstrap >/dev/null || [ -x /usr/sbin/debootstrap ] || missing+=(debootstrap)
command -v proot >/dev/null || missing+=(proot)
command -v "$QEMU" >/dev/null || missing+=(qemu-user-static)
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "installing ${missing[*]} (apt-get)"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}" >/dev/null ||
            fail "apt-get install ${missing[*]} failed (try: apt-get update)"
    else
        fail "needs ${missing[*]} on the host: sudo apt-get install ${missing[*]} (Debian/Ubuntu), then run again"
    fi
fi
PATH="$PATH:/usr/sbin:/sbin"
mkdir -p "$CACHE" "$LOG_DIR" || fail "cannot create $CACHE"

# -- 1. the arm64 root (cached) ---------------------------------------------------------------
if [ ! -e "$ROOT/.ranging-stage2-done" ]; then
    if [ ! -e "$ROOT/.ranging-stage1-done" ]; then
        step "arm64 root, first stage: debootstrap --foreign --arch=arm64 $SUITE → $ROOT (downloads ~100 MB)"
        rm -rf "$ROOT"
        debootstrap --foreign --arch=arm64 --variant=minbase --include="$GUEST_PACKAGES" \
            "$SUITE" "$ROOT" "$MIRROR" >"$LOG_DIR/debootstrap-1.log" 2>&1 ||
            fail "debootstrap (first stage) failed; see $LOG_DIR/debootstrap-1.log"
        touch "$ROOT/.ranging-stage1-done"
    fi
    step "arm64 root, second stage under proot + $QEMU (emulated dpkg: ~10-20 min)"
    watch_run "$LOG_DIR/debootstrap-2.log" guest /usr/bin/env DEBOOTSTRAP_DIR=/debootstrap /bin/sh /debootstrap/debootstrap --second-stage ||
        fail "debootstrap --second-stage failed; see $LOG_DIR/debootstrap-2.log (or rm -rf $ROOT and retry)"
    touch "$ROOT/.ranging-stage2-done"
else
    step "arm64 root: cached in $ROOT"
fi
arch=$(guest uname -m) || fail "cannot run programs in $ROOT under proot + $QEMU"
[ "$arch" = aarch64 ] || fail "the root reports machine '$arch', expected aarch64"
echo "guest: $(guest sh -c '. /etc/os-release; echo "$PRETTY_NAME"'), $(guest python3 --version), uname -m $arch"

# -- 2. the project, installed as the README says ---------------------------------------------
step "copying this checkout ($REPO) to $GUEST_DIR in the root"
dest="$ROOT$GUEST_DIR"
mkdir -p "$dest"
# Everything but the venv (kept: make reinstalls when pyproject.toml changed) is replaced; tar
# keeps the files' times, so numba's cache (NUMBA_CACHE_DIR, outside the tree) stays valid.
find "$dest" -mindepth 1 -maxdepth 1 ! -name .venv -exec rm -rf {} + || fail "cannot clear $dest"
(cd "$REPO" && git ls-files -co --exclude-standard -z | tar --null -T - -cf -) | tar -C "$dest" -xf - ||
    fail "copying the checkout failed (is $REPO a git checkout?)"

step "installing: make venv (python3 -m venv .venv; pip install -e '.[test]'; first time ~5-10 min emulated)"
watch_run "$LOG_DIR/install.log" guest sh -c "cd $GUEST_DIR && make venv PYTHON=python3" ||
    { tail -20 "$LOG_DIR/install.log"; fail "make venv failed in the arm64 root; see $LOG_DIR/install.log"; }
guest "$GUEST_DIR/.venv/bin/python" -c 'import platform, cv2, numba, zenoh
from importlib.metadata import version as v
print(platform.machine(), ", ".join(f"{d} {v(d)}" for d in ("numpy", "numba", "opencv-python-headless", "eclipse-zenoh", "foxglove-sdk")))' ||
    fail "the installed packages do not import in the arm64 root"

# -- 3. unit tests (in the background: the longest step), evaluate, the demo ------------------
# The matcher's kernels compiled into numba's cache first, alone: after a change to them the
# steps below would each compile them at once, emulated, and the CLI tests' 120 s run out.
step "the matcher's kernels into numba's cache (after a change to them: minutes emulated, else seconds)"
watch_run "$LOG_DIR/warm.log" guest sh -c "cd $GUEST_DIR && .venv/bin/python -c 'from service.stereo.matcher import warm_up; warm_up()'" ||
    { tail -20 "$LOG_DIR/warm.log"; fail "compiling the matcher's kernels failed in the arm64 root; see $LOG_DIR/warm.log"; }
TESTS="tests/unit/stereo tests/unit/wire tests/unit/firmware_link tests/unit/core/test_memory.py tests/unit/detect/test_fused_kernels.py tests/unit/detect/test_hsv_kernels.py tests/unit/detect/test_mask_kernels.py tests/unit/fusion/test_sector_scan_spans.py tests/unit/daemon/test_obstacle_chain.py"
# The C reference's tests are left out: under proot 5.1 + qemu-user gcc cannot start its own
# passes (vfork + exec of cc1 fails with ENOENT), so nothing compiles in the root.
SKIP=tests/unit/firmware_link/test_firmware_c.py
step "unit tests started beside the next steps (matcher, wire formats, serial framing, memory; ~30-60 min emulated): $TESTS"
echo "left out: $SKIP (gcc cannot run its passes under proot + qemu-user); log: $LOG_DIR/tests.log"
guest sh -c "cd $GUEST_DIR && .venv/bin/python -m pytest -q -rs -p no:cacheprovider --ignore=$SKIP $TESTS" \
    >"$LOG_DIR/tests.log" 2>&1 &
tests_pid=$!
# A failed step must not leave the emulated tests running (proot's children are this shell's
# grandchildren): they would go on writing into the next run's tests.log, on a tree it replaces.
kill_tree() {
    local child
    for child in $(pgrep -P "$1" 2>/dev/null); do kill_tree "$child"; done
    kill "$1" 2>/dev/null
}
trap 'kill_tree $tests_pid' EXIT

# -- 3a. evaluate, against the host ------------------------------------------------------------
# The same scenes on both sides: the vendored ones (the host alone may also see ../shared's,
# which the root has not: evaluate's default would then compare different scene sets).
EVAL_SCENES=tests/data/middlebury
step "ranging evaluate --windows 13 --json $EVAL_SCENES in the root, and the same on this host"
watch_run "$LOG_DIR/evaluate-arm64.err" guest sh -c "cd $GUEST_DIR && .venv/bin/ranging evaluate --windows 13 --json $EVAL_SCENES >/root/evaluate.json" ||
    fail "ranging evaluate failed in the arm64 root; see $LOG_DIR/evaluate-arm64.err"
cp "$ROOT/root/evaluate.json" "$LOG_DIR/evaluate-arm64.json"
HOST_PYTHON="${HOST_PYTHON:-$REPO/.venv/bin/python}"
if [ ! -x "$HOST_PYTHON" ]; then
    echo "no $HOST_PYTHON: make venv on the host first"
    make -C "$REPO" venv >"$LOG_DIR/host-install.log" 2>&1 || fail "make venv on the host failed; see $LOG_DIR/host-install.log"
fi
(cd "$REPO" && "$HOST_PYTHON" -m service evaluate --windows 13 --json $EVAL_SCENES) >"$LOG_DIR/evaluate-host.json" \
    2>"$LOG_DIR/evaluate-host.err" || fail "ranging evaluate failed on the host; see $LOG_DIR/evaluate-host.err"
"$HOST_PYTHON" - "$LOG_DIR/evaluate-host.json" "$LOG_DIR/evaluate-arm64.json" <<'EOF' || fail "evaluate: the arm64 figures differ from the host's (above)"
import json, sys

def figures(value):  # everything but the timings (ms, ms_per_pair)
    if isinstance(value, dict):
        return {k: figures(v) for k, v in value.items() if not k.startswith("ms")}
    if isinstance(value, list):
        return [figures(v) for v in value]
    return value

def rounded(value):
    if isinstance(value, float):
        return round(value, 2)
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [rounded(v) for v in value]
    return value

host, arm = (figures(json.load(open(p))) for p in sys.argv[1:3])
for h, a in zip(host["rows"], arm["rows"]):
    print(f"  {h['method']:>5} w{h['window']:<3} bad1 {h['bad1']:6.2f} % (x86)  {a['bad1']:6.2f} % (aarch64)"
          f"  mae {h['mae']:.3f} / {a['mae']:.3f}  density {h['density']:.2f} / {a['density']:.2f} %")
if host == arm:
    print("  every figure bit-identical to the host's")
elif rounded(host) == rounded(arm):
    diffs = {}

    def walk(h, a, method, key=""):  # the largest difference of each method's figure
        if isinstance(h, dict):
            method = h.get("method", method)
            for k in h:
                walk(h[k], a[k], method, key if k == "scenes" else k)
        elif isinstance(h, list):
            for u, v in zip(h, a):
                walk(u, v, method, key)
        elif h != a:
            label = f"{method} {key}".strip()
            diffs[label] = max(diffs.get(label, 0.0), abs(a - h))

    walk(host, arm, "")
    print("  equal to the printed precision (2 decimals); bit-identical but for "
          + ", ".join(f"{k} (by {d:.1e})" for k, d in sorted(diffs.items())))
else:
    sys.exit(1)
EOF

# -- 3b. the demo, watched ---------------------------------------------------------------------
PORT=$("$HOST_PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
ENDPOINT="tcp/127.0.0.1:$PORT"
READY_WAIT=1200 # set-up and the first objects: a first start renders the sim's loop (many minutes, emulated)
step "ranging serve --demo in the root (Zenoh on $ENDPOINT), watched for ${DEMO_SECONDS} s by ranging listen in the root, once objects flow"
# One shell in the root runs all three, so the demo gets its SIGINT (a signal to proot would kill it).
cat >"$ROOT/root/demo-check.sh" <<'EOF'
cd /root/ranging || exit 9
endpoint=$1 seconds=$2 ready_wait=$3
rm -f /root/demo.log /root/listen-first.log /root/listen.log /root/demo-result
.venv/bin/ranging serve --demo --set "zenoh.listen=[\"$endpoint\"]" >/root/demo.log 2>&1 &
d=$!
t=0
until grep -q "ranging: serving robot" /root/demo.log; do
    kill -0 $d 2>/dev/null || { echo "listen=- alive=no demo=died-in-set-up" >/root/demo-result; exit 0; }
    t=$((t + 1))
    [ $t -gt "$ready_wait" ] && { kill -INT $d; echo "listen=- alive=yes demo=not-up" >/root/demo-result; exit 0; }
    sleep 1
done
echo "serving after $t s of set-up; waiting for the first objects"
.venv/bin/ranging listen --connect "$endpoint" --count 1 --seconds "$ready_wait" --wait "$ready_wait" >/root/listen-first.log 2>&1
echo "first objects received; watching for $seconds s"
.venv/bin/ranging listen --connect "$endpoint" --seconds "$seconds" --wait 30 >/root/listen.log 2>&1
rc=$?
if kill -0 $d 2>/dev/null; then alive=yes; else alive=no; fi
kill -INT $d 2>/dev/null
wait $d
echo "listen=$rc alive=$alive demo=$?" >/root/demo-result
EOF
guest sh /root/demo-check.sh "$ENDPOINT" "$DEMO_SECONDS" "$READY_WAIT" &
demo=$!
trap 'kill $demo 2>/dev/null; kill_tree $tests_pid' EXIT
t=0
while kill -0 $demo 2>/dev/null; do
    sleep 5
    t=$((t + 5))
    [ $((t % 60)) = 0 ] && printf '  ... %d min: %s\n' $((t / 60)) "$(tail -n 1 "$ROOT/root/demo.log" 2>/dev/null | cut -c1-110)"
done
wait $demo
trap 'kill_tree $tests_pid' EXIT
cp "$ROOT/root/demo.log" "$LOG_DIR/demo.log" 2>/dev/null
cat "$ROOT/root/listen-first.log" "$ROOT/root/listen.log" >"$LOG_DIR/listen.log" 2>/dev/null
result=$(cat "$ROOT/root/demo-result" 2>/dev/null)
echo "demo: $result"
listen_rc=$(echo "$result" | sed -n 's/.*listen=\([^ ]*\).*/\1/p')
alive=$(echo "$result" | sed -n 's/.*alive=\([^ ]*\).*/\1/p')
demo_rc=$(echo "$result" | sed -n 's/.*demo=\([^ ]*\).*/\1/p')
[ "$demo_rc" = died-in-set-up ] && { tail -20 "$LOG_DIR/demo.log"; fail "the demo died during set-up in the arm64 root; see $LOG_DIR/demo.log"; }
[ "$demo_rc" = not-up ] && fail "the demo was not serving after $READY_WAIT s; see $LOG_DIR/demo.log"
objects=$(grep -c " objects seq=" "$ROOT/root/listen.log")
with_ball=$(grep " objects seq=" "$ROOT/root/listen.log" | grep -c "ball#")
statuses=$(grep -c " status " "$ROOT/root/listen.log")
grep "ranging: stopped after" "$LOG_DIR/demo.log" || true
echo "listen: $objects objects messages ($with_ball with a ball), $statuses status messages in ${DEMO_SECONDS} s; exit $listen_rc"
grep " objects seq=" "$LOG_DIR/listen.log" | grep "ball#" | tail -1 | cut -c1-160
grep " status " "$LOG_DIR/listen.log" | tail -1 | cut -c1-160
[ "$alive" = yes ] || { tail -20 "$LOG_DIR/demo.log"; fail "the demo died while being watched (exit $demo_rc); see $LOG_DIR/demo.log"; }
[ "$listen_rc" = 0 ] && [ "$objects" -gt 0 ] || fail "ranging listen received no objects (exit $listen_rc); see $LOG_DIR/listen.log"
[ "$with_ball" -gt 0 ] || fail "no objects message named a ball; see $LOG_DIR/listen.log"
[ "$demo_rc" = 0 ] || fail "the demo exited $demo_rc after SIGINT; see $LOG_DIR/demo.log"

# -- 3c. the unit tests' outcome --------------------------------------------------------------
step "waiting for the unit tests (log: $LOG_DIR/tests.log)"
t=0
while kill -0 $tests_pid 2>/dev/null; do
    sleep 5
    t=$((t + 5))
    [ $((t % 60)) = 0 ] && printf '  ... %d min: %s\n' $((t / 60)) "$(tail -n 1 "$LOG_DIR/tests.log" | cut -c1-110)"
done
wait $tests_pid
tests_rc=$?
grep -E '^(SKIPPED|FAILED|ERROR)|[0-9]+ (passed|failed)' "$LOG_DIR/tests.log"
[ "$tests_rc" = 0 ] || fail "unit tests failed in the arm64 root (exit $tests_rc); see $LOG_DIR/tests.log"

step "PASSED: aarch64 (emulated) — install, unit tests, evaluate = host, demo serving objects ($(date -u '+%Y-%m-%d %H:%M UTC'))"
