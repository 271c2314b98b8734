#!/usr/bin/env bash
# Scaling figure of sharded evaluations (README.md, "Scaling out"): the wall time of one
# model-based evaluation (a Gaussian model of the demo system, 100,000 rollouts × 50 steps) run
# by the server alone, in 2 shards with one `bridge-ope worker` beside it, and in 2 shards with no
# worker, three times each, interleaved. Every process is held to one thread
# (RAYON_NUM_THREADS=1, OPE_SAMPLER_THREADS=1), standing in for one machine each.
#   cargo build --release -p bridge-ope && benchmarks/scale-out.sh
set -euo pipefail
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1} OPE_SAMPLER_THREADS=${OPE_SAMPLER_THREADS:-1}
bin=$(realpath "${BIN:-target/release/bridge-ope}")
dir=$(mktemp -d /tmp/scale.XXXX)
cd "$dir"
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT
port=50071
server="http://127.0.0.1:$port"
$bin generate --out lg.mcap --policies policies/ --episodes 400 >/dev/null
OPE_LOG=warn $bin serve --no-worker --database db.sqlite --listen 127.0.0.1:$port > serve.log 2>&1 &
serve_pid=$!
sleep 2
OPE_LOG=warn $bin worker --database db.sqlite --worker-id trainer > trainer.log 2>&1 &
trainer=$!
$bin upload lg.mcap --name lg --server $server >/dev/null
$bin train --dataset 1 --kind gaussian --watch --server $server >/dev/null
kill $trainer; wait $trainer 2>/dev/null || true
run() { # shards workers
    local pids=()
    for w in $(seq 1 "$2"); do
        OPE_LOG=warn $bin worker --database db.sqlite --worker-id "w$w" > "w$w.log" 2>&1 & pids+=($!)
    done
    sleep 1
    local started=$(date +%s.%N)
    $bin evaluate --model 1 --policy policies/strong.json --horizon 50 --rollouts "${ROLLOUTS:-100000}" --seed 7 --shards "$1" --server $server --json > "eval-$1-$2.json"
    local ended=$(date +%s.%N)
    for p in "${pids[@]}"; do kill "$p"; wait "$p" 2>/dev/null || true; done
    python3 -c "import json,sys; e=json.load(open('eval-$1-$2.json')); est=e.get('estimate',e); print(f'shards $1, worker processes $2: {float(sys.argv[1])-float(sys.argv[2]):.2f} s, value {est[\"value\"]:.4f} ± {est[\"standardError\"]:.4f}')" "$ended" "$started"
}
for rep in 1 2 3; do
    run 1 0
    run 2 1
    run 2 0
done
kill $serve_pid
