#!/usr/bin/env bash
# Run benchmarks for this tree and for a git revision, alternately, on the same machine: the way
# to show that a change left the numbers where they were (bench/README.md, "Side by side").
#
#   bench/side_by_side.sh REV OUT_DIR [ROUNDS] -- BENCH [ARGS...] [-- BENCH [ARGS...] ...]
#   e.g. bench/side_by_side.sh 9e3d700 out/side 2 -- dns_bench --quick --backends ofzones -- client_bench
#
# REV is checked out as a detached worktree under OUT_DIR and run with this tree's virtual
# environment, its parts found first on PYTHONPATH (so both sides use the same installed
# packages: only the repository's code differs). Each round runs every benchmark once for this
# tree ("new") and once for REV ("old"), the order swapped every other round; each run's JSON
# goes to OUT_DIR/<bench>-<new|old>-<round>.json and its last line (the summary) is printed.
set -euo pipefail
[ $# -ge 4 ] || { sed -n 2,12p "$0"; exit 2; }
REV=$1 OUT=$2; shift 2
ROUNDS=2
if [ "$1" != "--" ]; then ROUNDS=$1; shift; fi
[ "$1" = "--" ] || { echo "expected -- before the first benchmark" >&2; exit 2; }
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${PY:-$ROOT/.venv/bin/python}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
OLD=$OUT/tree-$REV
[ -d "$OLD" ] || git -C "$ROOT" worktree add -q --detach "$OLD" "$REV"
OLDPP=$OLD/client-sdk/src:$OLD/registry/src:$OLD/dns/src:$OLD/vps-node/src:$OLD/deploy/testbed/src
[ -d "$OLD/deploy/server/src" ] && OLDPP=$OLDPP:$OLD/deploy/server/src

benches=() cur=""
shift
for a in "$@"; do
  if [ "$a" = "--" ]; then benches+=("$cur"); cur=""; else cur="${cur:+$cur }$a"; fi
done
[ -n "$cur" ] && benches+=("$cur")

run() {  # side round bench args...
  local side=$1 r=$2 name=$3; shift 3
  local dir=$ROOT pp=${PYTHONPATH:-}
  if [ "$side" = old ]; then dir=$OLD pp=$OLDPP; fi
  local out=$OUT/$name-$side-$r.json
  (cd "$dir" && PYTHONPATH=$pp "$PY" "bench/$name.py" "$@" >"$out" 2>"$OUT/$name-$side-$r.err") || {
    echo "$name $side round $r failed: $OUT/$name-$side-$r.err" >&2; return 1; }
  echo "$name $side $r: $(tail -n 1 "$out")"
}

for r in $(seq 1 "$ROUNDS"); do
  for b in "${benches[@]}"; do
    # shellcheck disable=SC2086
    set -- $b
    if [ $((r % 2)) = 1 ]; then run new "$r" "$@"; run old "$r" "$@"; else run old "$r" "$@"; run new "$r" "$@"; fi
  done
done
echo "worktree of $REV left at $OLD (git worktree remove $OLD)"
