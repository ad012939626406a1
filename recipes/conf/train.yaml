# torchrl-maf train: IDDPG-MAF and its baselines, one recipe (recipes/train.py).
# Override anything on the command line, e.g.
#   torchrl-maf train algorithm=iddpg env.n_aircraft=4 schedule=paper
defaults:
  - algorithm: iddpg_maf
  - schedule: cpu
  - _self_

env:
  preset: paper-n8        # storm_airspace.PRESETS
  n_aircraft: null        # null: the preset's
  overrides: {}           # any other AirspaceConfig field, e.g. +env.overrides.sigma=0.2

network:
  num_cells: 128           # hidden width of actor and critics (x depth)
  depth: 2

train_escape: false       # the filter's escape turn while learning (evaluation always flies it)
leave_penalty: 10.0       # subtracted from the learning reward when an aircraft leaves the box
timeout_penalty: 0.0      # >0: the step cap ends the learner's flight (no bootstrap) with this cost
cost_limit: 0.01          # paper epsilon, on the per-aircraft LOS rate of finished aircraft
seed: 0
torch_threads: 1          # 2-core CPU shared with the simulator: one thread each is fastest

eval:
  every: 20               # iterations between deterministic evaluations (0: only at the end)
  runs: 20                # scenarios per periodic evaluation
  final_runs: 100         # scenarios of the final evaluation (the paper's 100 runs)
  seed: 1000              # evaluation scenarios are fixed by this seed

checkpoint:
  every: 20               # iterations between periodic checkpoints (0: only the final one)
  save_buffer: false      # include the replay buffer (large): needed for a bit-exact resume

logger:
  backend: csv            # csv | wandb | none (progress.csv is always written)
  project: torchrl-maf
  wandb_mode: offline

stop_after: null          # run at most this many iterations now (the schedule stays the same)
resume: null              # path of a checkpoint.pt (or its run folder) to continue
run_dir: null             # null: hydra's output folder
progress_bar: true
figures: true

hydra:
  run:
    dir: runs/${algorithm.name}/${now:%Y%m%d-%H%M%S}
  job:
    chdir: false
