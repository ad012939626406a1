# torchrl-maf train-mappo (recipes/mappo.py): TorchRL's ClipPPOLoss (MAPPO / IPPO), a library
# baseline. Writes RUN_DIR/progress.csv, logs/, config.yaml, checkpoint.pt, eval.json and
# policy.pt (its deterministic actor and its filter: evaluate it again with torchrl-maf
# evaluate --methods policy:RUN_DIR/policy.pt). Override, e.g.
#   torchrl-maf train-mappo variant=ippo env.preset=paper-n4 schedule.iterations=200
#   torchrl-maf train-mappo resume=runs/mappo/<stamp>   # continue it there, stored config
#   torchrl-maf train-mappo filter=maf cost_critic=true  # PPO-Lagrangian behind MAF-Net
defaults:
  - filter: identity      # any registered filter (train's group): identity | projection |
                          # maf | maf_h1 | ...; its options as filter.* (filter.path=FILE)
  - lagrange_schema@lagrange  # the typed lagrange block (see below)
  - _self_

variant: mappo            # mappo: centralised critic on the global state; ippo: local critic
train_escape: false       # the filter's escape turn while collecting (evaluation always flies
                          # it), as in torchrl-maf train
leave_penalty: 10.0       # subtracted from the learning reward when an aircraft leaves the box,
                          # as in torchrl-maf train (0: the Eq. 12 reward as flown)
cost_critic: false        # true: Lagrangian PPO (OmniSafe's PPOLag): a cost value head, a cost
                          # GAE advantage A_c, the surrogate on (A_r - lambda A_c) / (1 + lambda)
cost_limit: 0.01          # with cost_critic: the limit on the batch's per-aircraft LOS rate
# lagrange: with cost_critic, the multiplier: train's algorithm.lagrange block, the defaults of
# torchrl_maf.algorithms.LagrangeConfig (dual ascent or PID, each key explained there), e.g.
# lagrange.type=pid lagrange.kp=0.1

env:
  preset: paper-n8
  overrides: {}           # AirspaceConfig fields, e.g. +env.overrides.sigma=0.1

network:
  num_cells: 128
  depth: 2

ppo:
  frames_per_batch: 9600  # env steps x scenarios per iteration (32 x 300)
  epochs: 4
  minibatch_size: 1600
  lr: 3.0e-4
  clip_epsilon: 0.2
  entropy_coef: 1.0e-3
  gamma: 0.99             # train's schedule=cpu (the paper's 0.95 lets leaving early pay)
  lmbda: 0.9
  max_grad_norm: 1.0
  reset_each_batch: false # true: every batch starts from fresh scenarios (those in flight at
                          # its end are dropped), so a resumed run repeats the uninterrupted
                          # one bit for bit; false (TorchRL's): scenarios carry over between
                          # batches, and a resumed run starts fresh ones

schedule:                 # the same keys as torchrl-maf train's schedule
  iterations: 30          # collected batches (total frames = iterations x ppo.frames_per_batch)
  n_envs: 32              # scenarios collected side by side

seed: 0
torch_threads: 1
progress_bar: true        # a tqdm bar like train's (false: one line per iteration)
figures: true             # learning_curves.png in the run folder at the end

eval:
  runs: 100               # final evaluation: the paper's 100 runs
  seed: 1000

checkpoint:
  every: 10               # iterations between periodic checkpoints (0: only the last one);
                          # a killed run loses at most this many iterations

logger:
  backend: csv            # csv | wandb | none (progress.csv is always written)
  project: torchrl-maf
  wandb_mode: offline

stop_after: null          # run at most this many iterations now (the schedule stays the same)
resume: null              # a run folder (or its checkpoint.pt): continue it there, with its
                          # stored config (only stop_after, progress_bar, figures,
                          # torch_threads, logger.*, checkpoint.*, eval.runs may change)
run_dir: null             # null: a fresh runs/<name>[+<filter>]/<YYYYmmdd-HHMMSS>[-N] (name:
                          # mappo, ippo, mappo_lag, ...); a folder that already holds a run is
                          # refused (resume it instead)

hydra:
  run:
    dir: .                 # hydra writes nothing: the recipe makes its own run folder
  output_subdir: null
  job_logging:
    root: null             # leave python logging alone: warnings still reach stderr
  job:
    chdir: false
