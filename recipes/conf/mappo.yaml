# torchrl-maf train-mappo (recipes/mappo.py): TorchRL's ClipPPOLoss (MAPPO / IPPO), a library
# baseline. Writes RUN_DIR/progress.csv, logs/, config.yaml, checkpoint.pt, eval.json and
# policy.pt (its deterministic actor: evaluate it again with torchrl-maf evaluate --methods
# policy:RUN_DIR/policy.pt). Override, e.g.
#   torchrl-maf train-mappo variant=ippo env.preset=paper-n4 schedule.iterations=200
#   torchrl-maf train-mappo resume=runs/mappo/<stamp>   # continue it there, stored config
variant: mappo            # mappo: centralised critic on the global state; ippo: local critic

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
  gamma: 0.95             # the paper's discount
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
run_dir: null             # null: a fresh runs/<name>/<YYYYmmdd-HHMMSS>[-N]; a folder that
                          # already holds a run is refused (resume it instead)

hydra:
  run:
    dir: .                 # hydra writes nothing: the recipe makes its own run folder
  output_subdir: null
  job_logging:
    root: null             # leave python logging alone: warnings still reach stderr
  job:
    chdir: false
