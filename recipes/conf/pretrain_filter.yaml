# torchrl-maf pretrain-filter: pre-train MAF-Net on simulator states (recipes/pretrain_filter.py).
# Override anything on the command line, e.g.
#   torchrl-maf pretrain-filter train.steps=500 data.n_states=50000
#   torchrl-maf pretrain-filter +env.max_turn_deg=15 checkpoint=mafnet_15deg.pt
#   torchrl-maf pretrain-filter logger.backend=wandb      # offline unless logger.wandb_mode=online

env: {}                   # AirspaceConfig fields of the config trained for (the mask layout:
                          # n_probes, max_turn_deg); e.g. +env.max_turn_deg=15

data:
  n_states: 200000        # training states (aircraft), drawn from the simulator
  heldout_states: 20000   # held-out states, other seed, measured during and after training
  num_envs: 32            # scenarios simulated side by side while drawing states
  every: 3                # read masks every this many steps
  # families of states (mode: straight | random_walk | random_heading), several sizes;
  # null: torchrl_maf.filters.data.DEFAULT_SETTINGS
  settings: null

model:
  hidden: 64
  depth: 2
  margin_deg: 3.0         # aim this far inside a safe bin (deg of heading)
  gate_temperature: 0.005 # soft bin membership width (action units)
  zeta: 1.0               # Head 3 penalty coefficient (paper: 1)
  residual_scale: 0.1     # bound of Head 2's learned residual

train:
  steps: 3000
  batch_size: 4096
  lr: 3.0e-3
  lr_end_factor: 0.05     # cosine decay to lr * this
  boundary_fraction: 0.2  # share of raw actions drawn near a bin edge
  choice_weight: 0.1      # weight of the choice cross-entropy
  eval_every: 500

logger:
  backend: csv            # csv | wandb | none (progress.csv is always written)
  project: torchrl-maf
  exp_name: pretrain_filter
  wandb_mode: offline

seed: 0
torch_threads: 1
progress_bar: true
run_dir: null             # null: a fresh runs/pretrain_filter/<YYYYmmdd-HHMMSS>
checkpoint: null          # null: <run_dir>/mafnet.pt; the shipped one is
                          # torchrl_maf/assets/mafnet_default.pt

hydra:
  run:
    dir: .                 # hydra writes nothing: the recipe makes its own run folder
  output_subdir: null
  job_logging:
    root: null             # leave python logging alone: warnings still reach stderr
  job:
    chdir: false
