#!/usr/bin/env bash
# Cuts the real corridor set (111 database + 111 query frames, pseudo-UTM north = 10 m per
# frame) into three disjoint stretches of the corridor in the standard layout, so that
# `vgloc train` can be checked on a small real set: frames 0-65 train, 66-87 val, 88-110
# test (each stretch its own place; links, no copies).
#   bench/corridor-splits.sh OUT [CORRIDOR=../shared/data/corridor/derived_gmberton_pseudo_utm]
set -euo pipefail
OUT=${1:?output folder}
SRC=$(realpath "${2:-../shared/data/corridor/derived_gmberton_pseudo_utm}")
[ -d "$SRC/images/test/database" ] || { echo "no corridor at $SRC"; exit 1; }
for role in database queries; do
    for f in "$SRC/images/test/$role"/*.jpg; do
        # @east@north@zone@band@lat@lon@frame@...: the 8th field is the frame number.
        frame=$((10#$(basename "$f" | cut -d@ -f8)))
        if [ "$frame" -le 65 ]; then split=train
        elif [ "$frame" -le 87 ]; then split=val
        else split=test; fi
        mkdir -p "$OUT/images/$split/$role"
        ln -sf "$f" "$OUT/images/$split/$role/"
    done
done
for s in train val test; do
    echo "$s: $(ls "$OUT/images/$s/database" | wc -l) database, $(ls "$OUT/images/$s/queries" | wc -l) queries"
done
