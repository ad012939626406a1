# torchrl-maf train: IDDPG-MAF and its baselines, one recipe (recipes/train.py).
# Override anything on the command line, e.g.
#   torchrl-maf train algorithm=iddpg env.n_aircraft=4 schedule=paper
defaults:
  - algorithm: iddpg_maf
  - schedule: cpu
  - train_schema          # the typed groups collector, eval, checkpoint, logger (see below)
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

# collector, eval, checkpoint, logger: typed groups, their keys, defaults and ranges in
# torchrl_maf/training/config.py (CollectorConfig, EvalConfig, CheckpointConfig, LoggerConfig,
# whose docstrings explain each key); this file states only what differs from those defaults
# (nothing). `torchrl-maf train --cfg job` prints every value. In short:
#   collector.workers      collecting processes (each flies schedule.n_envs / workers scenarios)
#   collector.backend      local | ray (Ray actors, on a local Ray instance or a cluster)
#   collector.sync         false: workers collect in the background while the trainer updates
#   collector.timeout      seconds any wait on a worker may last (docs/training.md, "Failures")
#   collector.ray_init     ray.init keyword arguments, e.g. +collector.ray_init.address=auto
#   eval.every             iterations between deterministic evaluations (0: only at the end)
#   eval.runs              scenarios per periodic evaluation
#   eval.final_runs        scenarios of the final evaluation (the paper's 100 runs)
#   eval.seed              evaluation scenarios are fixed by this seed
#   eval.target_reach      time to quality: null, a goal-reach rate in [0, 1] or a method
#                          (e.g. straight+maf); the first periodic evaluation at or above it
#   checkpoint.every       iterations between periodic checkpoints (0: only the final one)
#   checkpoint.save_buffer include the replay buffer (large): needed for a bit-exact resume
#   checkpoint.keep_best   also keep policy_best.pt, the best periodic evaluation's policy
#   logger.backend         csv | wandb | none (progress.csv is always written)
#   logger.project         the wandb project
#   logger.wandb_mode      offline | online | disabled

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
