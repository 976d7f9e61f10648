#!/usr/bin/env bash
# Runs a command next to a private Milvus Standalone (PyPI `milvus`, which listens on every
# interface): both live in a network namespace of their own with only loopback up, so the
# command reaches Milvus at 127.0.0.1:19530 and nothing outside can.
#
#   deploy/milvus-netns.sh COMMAND [ARGS...]
#
# Environment: MILVUS_VENV (a venv with `pip install milvus==2.3.5`, default
# /tmp/vgloc-milvus-venv), MILVUS_DATA (data folder, default a fresh temporary one, removed
# afterwards). COMMAND sees VGLOC_TEST_MILVUS=127.0.0.1:19530. Milvus is stopped cleanly
# (SIGTERM to the `milvus` process, wait, then its Python launcher) whatever COMMAND returns;
# the script exits with COMMAND's status.
set -euo pipefail

if [ "${VGLOC_IN_NETNS:-}" != 1 ]; then
    # Re-enter in a new network namespace (root: `unshare -n`; otherwise a user namespace).
    if [ "$(id -u)" = 0 ]; then
        exec env VGLOC_IN_NETNS=1 unshare -n -- "$0" "$@"
    else
        exec env VGLOC_IN_NETNS=1 unshare -rn -- "$0" "$@"
    fi
fi

if command -v ip >/dev/null; then
    ip link set lo up
else
    # No iproute2: SIOCSIFFLAGS (IFF_UP | IFF_LOOPBACK | IFF_RUNNING) on lo.
    python3 -c 'import fcntl, socket, struct; fcntl.ioctl(socket.socket(), 0x8914, struct.pack("16sH14x", b"lo", 0x49))'
fi
venv=${MILVUS_VENV:-/tmp/vgloc-milvus-venv}
own_data=0
if [ -z "${MILVUS_DATA:-}" ]; then
    MILVUS_DATA=$(mktemp -d /tmp/vgloc-milvus-data.XXXXXX)
    own_data=1
fi
mkdir -p "$MILVUS_DATA"
log="$MILVUS_DATA/launcher.log"
"$venv/bin/milvus-server" --data "$MILVUS_DATA" \
    --extra-config common.gracefulStopTimeout=10 >"$log" 2>&1 &
launcher=$!

stop_milvus() {
    local child
    child=$(pgrep -P "$launcher" -x milvus || true)
    if [ -n "$child" ]; then
        kill -TERM "$child" 2>/dev/null || true
        for _ in $(seq 1 150); do
            kill -0 "$child" 2>/dev/null || break
            sleep 0.1
        done
        kill -KILL "$child" 2>/dev/null || true
    fi
    kill -TERM "$launcher" 2>/dev/null || true
    wait "$launcher" 2>/dev/null || true
    if [ "$own_data" = 1 ]; then rm -rf "$MILVUS_DATA"; fi
}
trap stop_milvus EXIT

t0=$(date +%s.%N)
for _ in $(seq 1 600); do
    if (exec 3<>/dev/tcp/127.0.0.1/19530) 2>/dev/null; then break; fi
    if ! kill -0 "$launcher" 2>/dev/null; then
        echo "milvus-server exited; its log:" >&2
        tail -n 40 "$log" >&2
        exit 1
    fi
    sleep 0.1
done
if ! (exec 3<>/dev/tcp/127.0.0.1/19530) 2>/dev/null; then
    echo "Milvus did not listen on 127.0.0.1:19530 within 60 s; its log:" >&2
    tail -n 40 "$log" >&2
    exit 1
fi
echo "Milvus Standalone listening on 127.0.0.1:19530 after $(echo "$(date +%s.%N) - $t0" | bc) s (data $MILVUS_DATA)" >&2

set +e
VGLOC_TEST_MILVUS=127.0.0.1:19530 "$@"
status=$?
set -e
exit $status
