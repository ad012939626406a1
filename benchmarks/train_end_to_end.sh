#!/bin/bash
# Ten iterations of the default recipe, an old tree against this one, alternated.
#
#   git worktree add /tmp/old 250925e
#   bash benchmarks/train_end_to_end.sh /tmp/old /tmp/e2e [ROUNDS]
#   python benchmarks/train_end_to_end.py /tmp/e2e
#
# The old tree runs with its own package, simulator and recipes on PYTHONPATH (a shim maps
# torchrl_maf_recipes to its recipes/); this tree runs as installed. Variants per round: old,
# new, new with collector.sync=false, new with torch_threads=2. BUSY=1 adds a busy loop on
# the other core for the new variants.
set -eu
old=$1; out=$2; rounds=${3:-3}
mkdir -p "$out/shim"; ln -sfn "$old/recipes" "$out/shim/torchrl_maf_recipes"
common="schedule.iterations=10 eval.every=0 eval.final_runs=2 figures=false logger.backend=csv checkpoint.every=0 progress_bar=false"
run() { name=$1; shift; rm -rf "$out/$name"; (cd /tmp && "$@" $common run_dir="$out/$name" > "$out/$name.log" 2>&1); }
for r in $(seq "$rounds"); do
  if [ -z "${BUSY:-}" ]; then
    run "old_$r" env PYTHONPATH="$out/shim:$old:$old/envs" torchrl-maf train
  fi
  busy=""
  if [ -n "${BUSY:-}" ]; then python3 -c "while True: pass" & busy=$!; fi
  run "new_$r" torchrl-maf train
  run "async_$r" torchrl-maf train collector.sync=false
  run "threads2_$r" torchrl-maf train torch_threads=2
  if [ -n "$busy" ]; then kill "$busy"; fi
done
