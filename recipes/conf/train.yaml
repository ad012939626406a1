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
  exit_prior: false        # true: the actor learns a correction to straight-to-exit

train_escape: false       # the filter's escape turn while learning (evaluation always flies it)
leave_penalty: 10.0       # subtracted from the learning reward when an aircraft leaves the box
cost_limit: 0.01          # paper epsilon, on the per-aircraft LOS rate of finished aircraft
cost_measure: batch       # J_c for the multiplier: batch (the exploring batch's finished
                          # aircraft) | deterministic (n_envs fresh scenarios flown by the
                          # deterministic policy each iteration: what evaluation will see)
seed: 0
torch_threads: 1          # 2-core CPU shared with the simulator: one thread each is fastest
device: cpu               # cpu | cuda | cuda:N | auto: where the networks, the filter, the replay
                          # buffer and the update live (the simulator stays numpy on the CPU;
                          # its outputs move to the device once per step). Not with
                          # collector.workers > 1 (the workers fly on the CPU)

collector:
  workers: 1              # collecting processes (TorchRL's MultiSyncCollector when > 1; each
                          # flies schedule.n_envs / workers scenarios with its own seed)
  backend: local          # local (this machine) | ray (TorchRL's RayCollector: the workers are
                          # Ray actors, on a local Ray instance or a cluster; the ray extra)
  ray_init: {}            # ray.init keyword arguments, e.g. +collector.ray_init.address=auto
  sync: true              # false: TorchRL's MultiAsyncCollector, workers in the background each
                          # flying whole batches while the trainer updates (local only; the
                          # batches fly one round of updates older weights; not bit-reproducible)
  timeout: 300            # seconds any wait on a worker may last (start-up, a batch, a weight
                          # sync); past it, or at once if a worker dies, the run saves its last
                          # whole iteration and ends with one line (docs/training.md, "Failures")

eval:
  every: 20               # iterations between deterministic evaluations (0: only at the end)
  runs: 20                # scenarios per periodic evaluation
  final_runs: 100         # scenarios of the final evaluation (the paper's 100 runs)
  seed: 1000              # evaluation scenarios are fixed by this seed
  target_reach: null      # time to quality: a goal-reach rate in [0, 1], or a method (e.g.
                          # straight+maf: its goal reach on these eval.runs scenarios of
                          # eval.seed, flown once at the start); the first periodic evaluation
                          # at or above it is logged (ttq_* columns) and kept in policy.pt

checkpoint:
  every: 20               # iterations between periodic checkpoints (0: only the final one);
                          # a killed run loses at most this many iterations
  save_buffer: false      # include the replay buffer (large): needed for a bit-exact resume
  keep_best: false        # also keep policy_best.pt: the policy of the best periodic
                          # evaluation (goal reach minus LOS rate, on eval.runs of eval.seed)

logger:
  backend: csv            # csv | wandb | none (progress.csv is always written)
  project: torchrl-maf
  wandb_mode: offline

stop_after: null          # run at most this many iterations now (the schedule stays the same)
resume: null              # a run folder (or its checkpoint.pt): continue it there, with its
                          # stored config (only stop_after, progress_bar, figures, torch_threads,
                          # device, collector.*, logger.*, checkpoint.*, eval.every, eval.final_runs
                          # may change)
run_dir: null             # null: a fresh runs/<algorithm>[+<filter>]/<YYYYmmdd-HHMMSS>[-N]
                          # (+<filter> when not the algorithm's default); a folder that
                          # already holds a run is refused (resume it instead)
progress_bar: true
figures: true

# The recipe makes its run folder itself (unique, locked; see run_dir), so hydra writes
# nothing: no output folder of its own (".": the current one, already there), no .hydra/
# copy (config.yaml in the run folder is the run's config), and no job log file (train.log
# stayed empty: the recipe reports through progress.csv, logs/, eval.json and stdout).
hydra:
  run:
    dir: .
  output_subdir: null
  job_logging:
    root: null             # leave python logging alone: warnings still reach stderr
  job:
    chdir: false
