#!/usr/bin/env bash
# Regenerate the checked-in golden runs under results/baselines/ (used by `snowbench compare`).
#
#   benchmarks/make_baselines.sh            # both baselines
#   benchmarks/make_baselines.sh wads-mini  # one of them
#
# Small on purpose (a few scans, no stored arrays or score samples): `snowbench compare` only
# needs manifest.json and records.csv. The working folder parts/ is removed after the run.
# Each baseline gets a COMMAND.md with the exact command, commit and machine.
set -euo pipefail
cd "$(dirname "$0")/.."
SB=${SNOWBENCH:-.venv/bin/snowbench}
DATA=${SNOWBENCH_DATA:-../shared/data}
FILTERS=${SNOWBENCH_BASELINE_FILTERS:-none,all,random,zero_intensity,dror,dsor,lior,dlior,ddior,ror,sor,lisnownet,liornet}

make_one() {
    local name=$1; shift
    local out=results/baselines/$name
    rm -rf "$out"
    local cmd=("$SB" run --filters "$FILTERS" "$@" --keep-arrays 0 --no-scores --quiet --out "$out")
    echo "+ ${cmd[*]}" >&2
    nice "${cmd[@]}" > /dev/null
    rm -rf "$out/parts"
    {
        echo "# Baseline \`$name\`"
        echo
        echo "Produced by \`benchmarks/make_baselines.sh $name\`, i.e.:"
        echo
        echo '```'
        echo "${cmd[*]}"
        echo "rm -rf $out/parts"
        echo '```'
        echo
        echo "- date (UTC): $(date -u +%Y-%m-%dT%H:%M:%SZ)"
        echo "- git commit: $(git rev-parse HEAD)$(git diff --quiet HEAD -- . ':!results' 2>/dev/null || echo ' (working tree dirty)')"
        echo "- machine: $(uname -srm), $(nproc) CPUs"
        echo
        echo "Check a fresh run against it (timings compare only on the same machine):"
        echo
        echo '```'
        echo "${cmd[*]/--out $out/--out /tmp/check-$name}" | sed "s#--out $out#--out /tmp/check-$name#"
        echo "$SB compare $out /tmp/check-$name"
        echo '```'
    } > "$out/COMMAND.md"
    echo "wrote $out" >&2
}

want=${1:-all}
if [[ $want == all || $want == synthetic-default ]]; then
    make_one synthetic-default --dataset synthetic-default --max-scans 4
fi
if [[ $want == all || $want == wads-mini ]]; then
    if [[ -d $DATA/wads-mini ]]; then
        make_one wads-mini --dataset wads --data-root "$DATA/wads-mini" --max-scans 3
    else
        echo "skip wads-mini: $DATA/wads-mini not found (set SNOWBENCH_DATA)" >&2
    fi
fi
# The docs quote tables of these runs between regen markers: rewrite them from the new runs.
"${SNOWBENCH_PYTHON:-.venv/bin/python}" tools/regen_docs.py
