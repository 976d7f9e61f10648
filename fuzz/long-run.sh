#!/usr/bin/env bash
# The long fuzz run recorded in RELIABILITY.md: every target gets CPU_SECONDS of CPU time
# (not wall time: on a shared machine a wall-clock budget says nothing), in chunks of
# CHUNK wall seconds with a fresh seed each, LANES targets at a time, under `nice`.
# A finding stops that target's lane and is saved under fuzz/out/long/findings/.
#   [NICE=10] fuzz/long-run.sh [CPU_SECONDS=360] [LANES=2] [CHUNK=60]
# Prints one line per chunk and a per-target total (mutations, CPU s, findings).
set -euo pipefail
cd "$(dirname "$0")/.."
CPU_SECONDS=${1:-360}
LANES=${2:-2}
CHUNK=${3:-60}
out=fuzz/out/long
mkdir -p "$out/findings"
# A copy of the driver, so that a rebuild during the run does not change what runs.
bin="$out/vgloc-fuzz"
cp target/release/vgloc-fuzz "$bin"

one_target() {
    local target=$1 cpu=0 runs=0 seed
    seed=$((20261215 * 100 + $(printf '%s' "$target" | cksum | cut -c1-4)))
    while awk -v c="$cpu" -v b="$CPU_SECONDS" 'BEGIN { exit !(c < b) }'; do
        seed=$((seed + 1))
        line=$(nice -n "${NICE:-10}" "$bin" mutate "$target" "fuzz/corpus/$target" --seconds "$CHUNK" \
            --seed "$seed" --findings "$out/findings" 2>&1 | tail -1) || {
            echo "$target: FINDING with seed $seed: $line"
            echo "$target total: $runs mutations, $cpu CPU s, FINDING"
            return 0
        }
        echo "$target: $line"
        # "... and N mutations (seed S) in W s (C s CPU) ..."
        runs=$((runs + $(sed -n 's/.* and \([0-9]*\) mutations.*/\1/p' <<<"$line")))
        cpu=$(awk -v c="$cpu" -v d="$(sed -n 's/.*s (\([0-9.]*\) s CPU).*/\1/p' <<<"$line")" \
            'BEGIN { print c + d }')
    done
    echo "$target total: $runs mutations, $cpu CPU s, 0 findings"
}

export -f one_target
export bin out CPU_SECONDS CHUNK NICE
"$bin" list | awk '{print $1}' | xargs -P "$LANES" -I{} bash -c 'one_target {}'
