algorithm:
  name: iddpg_maf
  family: ddpg
  share_params: true
  centralised_critic: true
  cost_critic: true
  lagrange:
    type: dual
    lr: 0.5
    init: 0.0
    kp: 0.05
    ki: 0.01
    kd: 0.05
    ema_alpha: 0.1
    delay: 10
    max_value: 20.0
  n_steps: 1
  detour_weight: 1.0
filter:
  name: maf
  path: null
  escape: true
schedule:
  name: cpu
  n_envs: 16
  iterations: 200
  updates_per_batch: 64
  batch_size: 128
  buffer_size: 40000
  lr_actor: 0.0005
  lr_critic: 0.001
  tau: 0.01
  gamma: 0.99
  sigma_init: 1.0
  sigma_end: 0.03
  anneal_frac: 0.3
  grad_clip: 10.0
env:
  preset: paper-n8
  n_aircraft: null
  overrides: {}
network:
  num_cells: 128
  depth: 2
  exit_prior: false
train_escape: false
leave_penalty: 10.0
cost_limit: 0.01
cost_measure: batch
seed: 1
torch_threads: 1
device: cpu
collector:
  workers: 1
  backend: local
  ray_init: {}
  sync: true
  timeout: 300
eval:
  every: 20
  runs: 20
  final_runs: 100
  seed: 1000
  target_reach: null
checkpoint:
  every: 20
  save_buffer: false
  keep_best: false
logger:
  backend: csv
  project: torchrl-maf
  wandb_mode: offline
stop_after: null
resume: null
run_dir: /work/runs_lib2/iddpg_maf_s1
progress_bar: false
figures: true
