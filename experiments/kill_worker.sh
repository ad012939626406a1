#!/usr/bin/env bash
# Kill one collecting worker of a running `torchrl-maf train` after DELAY seconds and report how
# the trainer ended (docs/training.md, "Failures": it must end within seconds, with one line).
#
#   bash experiments/kill_worker.sh DELAY [overrides...]
#   bash experiments/kill_worker.sh 30 schedule.updates_per_batch=300      # kill during updates
#   bash experiments/kill_worker.sh 25 collector.sync=false collector.workers=1
#
# Runs in a scratch folder (KILL_DIR, default /tmp/kill_worker); the outer `timeout 150` is what
# a hang looks like (rc 124).
set -uo pipefail
delay="$1"; shift
dir="${KILL_DIR:-/tmp/kill_worker}"; mkdir -p "$dir"; cd "$dir"; rm -rf "run_$delay"
timeout 150 torchrl-maf train schedule=tiny schedule.iterations=40 schedule.n_envs=4 \
  collector.workers=2 eval.every=0 eval.final_runs=2 figures=false progress_bar=false \
  checkpoint.every=2 run_dir="run_$delay" "$@" > "out_$delay.txt" 2>&1 &
outer=$!
sleep "$delay"
trainer=$(pgrep -P "$outer" | head -1)
worker=$(pgrep -P "$trainer" | tail -1)  # the last child: a worker (not the resource tracker)
echo "trainer $trainer, children: $(pgrep -P "$trainer" | tr '\n' ' '), killing $worker"
kill -9 "$worker"
start=$(date +%s); wait "$outer"; rc=$?
echo "rc=$rc after $(( $(date +%s) - start )) s"
tail -n 1 "out_$delay.txt"
