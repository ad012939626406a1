filter:
  name: identity
  escape: false
variant: mappo
train_escape: false
leave_penalty: 10.0
cost_critic: false
cost_limit: 0.01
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
env:
  preset: paper-n8
  overrides: {}
network:
  num_cells: 128
  depth: 2
ppo:
  frames_per_batch: 9600
  epochs: 4
  minibatch_size: 1600
  lr: 0.0003
  clip_epsilon: 0.2
  entropy_coef: 0.001
  gamma: 0.99
  lmbda: 0.9
  max_grad_norm: 1.0
  reset_each_batch: false
schedule:
  iterations: 50
  n_envs: 32
seed: 2
torch_threads: 1
progress_bar: false
figures: true
eval:
  runs: 100
  seed: 1000
checkpoint:
  every: 10
logger:
  backend: csv
  project: torchrl-maf
  wandb_mode: offline
stop_after: null
resume: null
run_dir: /work/runs_lib2/mappo_s2
