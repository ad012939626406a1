#!/usr/bin/env bash
# TorchRL's MAPPO, IPPO and MADDPG on paper-n8, with and without MAF-Net, beside IDDPG-MAF, at
# train's frame budget (480,000 frames), 3 training seeds each; then every policy flown on
# paper-n4, n6 and n8 (300 held-out runs of seed 2026, the runs of docs/results/paper.md).
# docs/results/baselines_paper.md has the results and says what each step measured.
#
#   bash experiments/library_baselines.sh train RUNS   # 20 runs, two at a time (~90 min, 2 cores)
#   bash experiments/library_baselines.sh copy RUNS    # the small files into docs/results
#   bash experiments/library_baselines.sh eval         # the tables (~25 min)
#
# RUNS is the folder of the training runs (e.g. /work/runs_lib2). A run whose eval.json exists
# is skipped, so a step can be started again after a stop.
set -euo pipefail
cd "$(dirname "$0")/.."
step=${1:?train, copy or eval}
R=${2:-}
out=docs/results/baselines_paper
T=$out/training_fair  # the committed copies: what the tables evaluate

# same budget for all: 480,000 frames = train's default (200 iterations x 16 x 150);
# MAPPO/IPPO: 50 x 9,600; MADDPG: 150 x 3,200. Rewards: train's (leave_penalty 10, gamma 0.99:
# the recipes' defaults)
ppo() {
  for S in 0 1 2; do
    for V in "mappo filter=maf:mappo_maf" "mappo:mappo" "ippo filter=maf:ippo_maf" "ippo:ippo"; do
      name=${V##*:}
      read -r variant filter <<<"${V%%:*}"
      [ -f "$R/${name}_s$S/eval.json" ] && continue
      rm -rf "$R/${name}_s$S"
      nice -n 5 torchrl-maf train-mappo variant="$variant" ${filter:+"$filter"} \
        schedule.iterations=50 env.preset=paper-n8 seed=$S progress_bar=false \
        run_dir="$R/${name}_s$S" >"$R/${name}_s$S.log" 2>&1
    done
  done
}
ddpg() {
  for S in 0 1 2; do
    for V in "filter=maf:maddpg_maf" "filter=identity:maddpg"; do
      name=${V##*:}
      [ -f "$R/${name}_s$S/eval.json" ] && continue
      rm -rf "$R/${name}_s$S"
      nice -n 5 torchrl-maf train-maddpg "${V%%:*}" schedule.iterations=150 env.preset=paper-n8 \
        seed=$S progress_bar=false run_dir="$R/${name}_s$S" >"$R/${name}_s$S.log" 2>&1
    done
  done
  for S in 1 2; do  # IDDPG-MAF's other seeds (seed 0 is the shipped iddpg_maf)
    [ -f "$R/iddpg_maf_s$S/eval.json" ] && continue
    rm -rf "$R/iddpg_maf_s$S"
    nice -n 5 torchrl-maf train seed=$S progress_bar=false run_dir="$R/iddpg_maf_s$S" \
      >"$R/iddpg_maf_s$S.log" 2>&1
  done
}

if [ "$step" = train ]; then
  mkdir -p "${R:?the folder of the training runs}"
  ppo &
  ddpg &
  wait
  exit 0
fi
if [ "$step" = copy ]; then  # the policy, its log, config and final score (no checkpoint)
  for d in "${R:?the folder of the training runs}"/*_s[0-9]; do
    [ -f "$d/eval.json" ] || continue
    mkdir -p "$T/$(basename "$d")"
    cp "$d"/{policy.pt,progress.csv,config.yaml,eval.json} "$T/$(basename "$d")/"
  done
  exit 0
fi

variants=()
add() {  # add LABEL NAME: the three seeds of runs NAME_s0..2
  variants+=(--variant "$1=policy:$T/$2_s0,policy:$T/$2_s1,policy:$T/$2_s2")
}
add "MAPPO + MAF-Net" mappo_maf
add "MAPPO" mappo
add "IPPO + MAF-Net" ippo_maf
add "IPPO" ippo
add "MADDPG + MAF-Net" maddpg_maf
add "MADDPG" maddpg
variants+=(--variant "IDDPG-MAF=policy:iddpg_maf,policy:$T/iddpg_maf_s1,policy:$T/iddpg_maf_s2")
mkdir -p "$out/fair_seed2026"
for N in 8 6 4; do
  python experiments/learning_eval.py --preset "paper-n$N" --seed 2026 --runs 300 \
    --refs "straight+maf,policy:iddpg_maf" "${variants[@]}" \
    --out "$out/fair_seed2026/paper-n$N" >"$out/fair_seed2026/paper-n$N.md"
done
