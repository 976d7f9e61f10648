#!/usr/bin/env bash
# The short fuzz pass: every target of fuzz/ replays its seed corpus and its regression
# inputs, then runs a bounded, seeded random mutation of the corpus (a per-input memory limit
# of 1 GiB and a 5 s hang watchdog; a crash, hang or out-of-memory fails CI and saves the
# input under fuzz/findings/). Built with the release profile into the main target folder,
# so it reuses what `cargo test --release` built. The long coverage-guided run is AFL++
# (`cargo afl`, see RELIABILITY.md): building AFL++ and an instrumented vgloc takes far more
# than this pass's 3 minutes on a fresh machine, so CI runs the same targets without it.
set -euo pipefail
cd "$(dirname "$0")/../.."
SECONDS_PER_TARGET=${FUZZ_SECONDS_PER_TARGET:-6}

# The fuzz crate's own lock must pin what the main lock pins: one version apart (zip 9.10 vs
# 9.9 until stop 39) and the driver's build compiles that crate, candle and vgloc again
# instead of reusing what `cargo test --release` built.
drift=$(python3 - <<'PY'
import tomllib
def pins(path):
    lock = tomllib.load(open(path, "rb"))["package"]
    return {(p["name"], p["version"]): p.get("dependencies", []) for p in lock}
main, fuzz = pins("Cargo.lock"), pins("fuzz/Cargo.lock")
names = {n for n, _ in main}
# A shared crate at another version, or one whose dependencies resolve elsewhere.
print(" ".join(f"{n} {v}" for (n, v), deps in sorted(fuzz.items())
               if n in names and main.get((n, v)) != deps and n != "vgloc"))
PY
)
if [ -n "$drift" ]; then
    echo "fuzz/Cargo.lock resolves these shared crates unlike Cargo.lock: $drift"
    echo "fix: cp Cargo.lock fuzz/Cargo.lock && cargo metadata --manifest-path fuzz/Cargo.toml --format-version 1 >/dev/null"
    exit 1
fi

t0=$SECONDS
CARGO_TARGET_DIR="$PWD/target" cargo build --release --locked --manifest-path fuzz/Cargo.toml
echo "fuzz: driver built in $((SECONDS - t0)) s"
bin=target/release/vgloc-fuzz
findings=$(mktemp -d)
trap 'rm -rf "$findings"' EXIT

# The driver must catch what it looks for, or a green pass means nothing.
for what in panic oom hang; do
    printf '%s' "$what" > "$findings/in"
    # In a shell of its own, so that its "Aborted" notice goes to the log too.
    if bash -c '"$0" mutate selftest "$1/in" --runs 0 --timeout-ms 500 --findings "$1"; exit $?' \
        "$bin" "$findings" > "$findings/log" 2>&1; then
        echo "fuzz: the driver did not catch a deliberate $what"; exit 1
    fi
    grep -q "input saved" "$findings/log" || { cat "$findings/log"; exit 1; }
done
rm -f "$findings"/*

status=0
for target in $("$bin" list | awk '{print $1}'); do
    if [ -d "fuzz/regressions/$target" ]; then
        "$bin" replay "$target" "fuzz/regressions/$target" 2>/dev/null || status=1
    fi
    "$bin" mutate "$target" "fuzz/corpus/$target" --seconds "$SECONDS_PER_TARGET" \
        --seed "${FUZZ_SEED:-$RANDOM}" --findings "$findings" || status=1
done
if [ "$status" != 0 ]; then
    echo "fuzz: findings (kept in fuzz/findings/):"
    mkdir -p fuzz/findings && cp -v "$findings"/* fuzz/findings/ || true
    exit 1
fi
echo "fuzz: $(ls fuzz/corpus | wc -l) targets, 0 crashes, hangs or out-of-memory"
