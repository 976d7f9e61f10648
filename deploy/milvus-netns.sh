#!/usr/bin/env bash
# Runs a command next to a private Milvus Standalone (PyPI `milvus`, which listens on every
# interface): both live in a network namespace of their own with only loopback up, so the
# command reaches Milvus at 127.0.0.1:19530 and nothing outside can.
#
#   deploy/milvus-netns.sh COMMAND [ARGS...]
#
# Environment: MILVUS_VENV (a venv with `pip install milvus==2.3.5`, default
# /tmp/vgloc-milvus-venv), MILVUS_DATA (data folder, default a fresh temporary one, removed
# afterwards). COMMAND sees VGLOC_TEST_MILVUS=127.0.0.1:19530, and VGLOC_TEST_MILVUS_CTL,
# this script, which COMMAND may run as `$VGLOC_TEST_MILVUS_CTL stop` and `... start` to
# stop Milvus cleanly and start it again on the same data (tests of an engine that goes
# away). Milvus is stopped cleanly (SIGTERM to the `milvus` process, wait, then its Python
# launcher) whatever COMMAND returns; the script exits with COMMAND's status.
set -euo pipefail
self=$(cd "$(dirname "$0")" && pwd)/$(basename "$0")

if [ "${VGLOC_IN_NETNS:-}" != 1 ]; then
    # Re-enter in a new network namespace (root: `unshare -n`; otherwise a user namespace).
    if [ "$(id -u)" = 0 ]; then
        exec env VGLOC_IN_NETNS=1 unshare -n -- "$self" "$@"
    else
        exec env VGLOC_IN_NETNS=1 unshare -rn -- "$self" "$@"
    fi
fi

if command -v ip >/dev/null; then
    ip link set lo up
else
    # No iproute2: SIOCSIFFLAGS (IFF_UP | IFF_LOOPBACK | IFF_RUNNING) on lo.
    python3 -c 'import fcntl, socket, struct; fcntl.ioctl(socket.socket(), 0x8914, struct.pack("16sH14x", b"lo", 0x49))'
fi
venv=${MILVUS_VENV:-/tmp/vgloc-milvus-venv}

# True when process $1 has exited (a zombie counts: nobody may be left to reap it).
gone() {
    ! kill -0 "$1" 2>/dev/null || grep -q '^[0-9]* ([^)]*) Z' "/proc/$1/stat" 2>/dev/null
}

listening() { (exec 3<>/dev/tcp/127.0.0.1/19530) 2>/dev/null; }

# Starts milvus-server on $MILVUS_DATA (its pid in launcher.pid) and waits for its port.
start_milvus() {
    local log="$MILVUS_DATA/launcher.log" launcher t0
    "$venv/bin/milvus-server" --data "$MILVUS_DATA" \
        --extra-config common.gracefulStopTimeout=10 </dev/null >>"$log" 2>&1 &
    launcher=$!
    echo "$launcher" >"$MILVUS_DATA/launcher.pid"
    t0=$(date +%s.%N)
    for _ in $(seq 1 600); do
        if listening; then break; fi
        if gone "$launcher"; then
            echo "milvus-server exited; its log:" >&2
            tail -n 40 "$log" >&2
            return 1
        fi
        sleep 0.1
    done
    if ! listening; then
        echo "Milvus did not listen on 127.0.0.1:19530 within 60 s; its log:" >&2
        tail -n 40 "$log" >&2
        return 1
    fi
    echo "Milvus Standalone listening on 127.0.0.1:19530 after $(echo "$(date +%s.%N) - $t0" | bc) s (data $MILVUS_DATA)" >&2
}

# SIGTERM to the `milvus` process (graceful stop, up to 15 s), then to its launcher.
stop_milvus() {
    local launcher child
    launcher=$(cat "$MILVUS_DATA/launcher.pid" 2>/dev/null || true)
    [ -n "$launcher" ] || return 0
    child=$(pgrep -P "$launcher" -x milvus || true)
    if [ -n "$child" ]; then
        kill -TERM "$child" 2>/dev/null || true
        for _ in $(seq 1 150); do
            gone "$child" && break
            sleep 0.1
        done
        kill -KILL "$child" 2>/dev/null || true
    fi
    kill -TERM "$launcher" 2>/dev/null || true
    wait "$launcher" 2>/dev/null || true # reaps it when this shell started it
    for _ in $(seq 1 100); do
        gone "$launcher" && break
        sleep 0.1
    done
    rm -f "$MILVUS_DATA/launcher.pid"
}

if [ "${1:-}" = stop ] || [ "${1:-}" = start ]; then
    # Control mode, from COMMAND (inside the namespace, same data folder).
    [ "${VGLOC_IN_NETNS:-}" = 1 ] && [ -n "${MILVUS_DATA:-}" ] ||
        { echo "$0 $1: run me from the command of deploy/milvus-netns.sh" >&2; exit 2; }
    "${1}_milvus"
    exit
fi

own_data=0
if [ -z "${MILVUS_DATA:-}" ]; then
    MILVUS_DATA=$(mktemp -d /tmp/vgloc-milvus-data.XXXXXX)
    own_data=1
fi
mkdir -p "$MILVUS_DATA"
export MILVUS_DATA MILVUS_VENV=$venv
cleanup() {
    stop_milvus
    if [ "$own_data" = 1 ]; then rm -rf "$MILVUS_DATA"; fi
}
trap cleanup EXIT
start_milvus

set +e
VGLOC_TEST_MILVUS=127.0.0.1:19530 VGLOC_TEST_MILVUS_CTL=$self "$@"
status=$?
set -e
exit $status
