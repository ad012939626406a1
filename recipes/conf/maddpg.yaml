# torchrl-maf train-maddpg (recipes/maddpg.py): TorchRL's DDPGLoss with the main recipe's
# actor and critics (MADDPG: centralised critic; critic=local: independent critics), a library
# baseline. Writes RUN_DIR/progress.csv, logs/, config.yaml, checkpoint.pt, eval.json and
# policy.pt (actor and filter: evaluate it again with torchrl-maf evaluate --methods
# policy:RUN_DIR/policy.pt).
# Override, e.g.
#   torchrl-maf train-maddpg critic=local env.preset=paper-n4 schedule.iterations=200
#   torchrl-maf train-maddpg resume=runs/maddpg/<stamp>   # continue it there, stored config
#   torchrl-maf train-maddpg filter=maf                    # behind MAF-Net: runs/maddpg+maf/
defaults:
  - filter: identity      # any registered filter (train's group): identity | projection |
                          # maf | maf_h1 | ...; its options as filter.* (filter.path=FILE)
  - _self_

critic: centralised       # centralised (own obs and action, global state, every aircraft's
                          # action) | local (own obs and action)
train_escape: false       # the filter's escape turn while collecting and in the loss
                          # (evaluation always flies it), as in torchrl-maf train
leave_penalty: 10.0       # subtracted from the learning reward when an aircraft leaves the box,
                          # as in torchrl-maf train (0: the Eq. 12 reward as flown)

env:
  preset: paper-n8
  overrides: {}

network:
  num_cells: 128
  depth: 2

ddpg:
  frames_per_batch: 3200  # 32 scenarios x 100 steps per iteration
  updates_per_batch: 50
  batch_size: 512         # the paper's batch
  buffer_size: 100000     # the paper's buffer
  lr_actor: 1.0e-4        # the paper's lr
  lr_critic: 1.0e-3
  gamma: 0.99             # train's schedule=cpu (the paper's 0.95 lets leaving early pay)
  tau: 0.01               # the paper's soft update
  noise_init: 1.0         # exploration noise 1 -> 0.03 as in the paper
  noise_end: 0.03
  noise_steps: 200000     # frames over which the noise anneals
  reset_each_batch: false # true: every batch starts from fresh scenarios (those in flight at
                          # its end are dropped), so a resumed run with the saved buffer
                          # repeats the uninterrupted one bit for bit; false (TorchRL's):
                          # scenarios carry over between batches, a resumed run starts fresh ones

schedule:                 # the same keys as torchrl-maf train's schedule
  iterations: 60          # collected batches (total frames = iterations x ddpg.frames_per_batch)
  n_envs: 32              # scenarios collected side by side

seed: 0
torch_threads: 1
progress_bar: true        # a tqdm bar like train's (false: one line per iteration)
figures: true             # learning_curves.png in the run folder at the end

eval:
  runs: 100
  seed: 1000

checkpoint:
  every: 10               # iterations between periodic checkpoints (0: only the last one);
                          # a killed run loses at most this many iterations
  save_buffer: false      # include the replay buffer (large): needed for a bit-exact resume

logger:
  backend: csv            # csv | wandb | none (progress.csv is always written)
  project: torchrl-maf
  wandb_mode: offline

stop_after: null          # run at most this many iterations now (the schedule stays the same)
resume: null              # a run folder (or its checkpoint.pt): continue it there, with its
                          # stored config (only stop_after, progress_bar, figures,
                          # torch_threads, logger.*, checkpoint.*, eval.runs may change)
run_dir: null             # null: a fresh runs/<name>[+<filter>]/<YYYYmmdd-HHMMSS>[-N] (name:
                          # maddpg, iddpg_torchrl); a folder that already holds a run is
                          # refused (resume it instead)

hydra:
  run:
    dir: .                 # hydra writes nothing: the recipe makes its own run folder
  output_subdir: null
  job_logging:
    root: null             # leave python logging alone: warnings still reach stderr
  job:
    chdir: false
