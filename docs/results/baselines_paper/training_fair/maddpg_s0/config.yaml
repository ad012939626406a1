filter:
  name: identity
  escape: false
critic: centralised
train_escape: false
leave_penalty: 10.0
env:
  preset: paper-n8
  overrides: {}
network:
  num_cells: 128
  depth: 2
ddpg:
  frames_per_batch: 3200
  updates_per_batch: 50
  batch_size: 512
  buffer_size: 100000
  lr_actor: 0.0001
  lr_critic: 0.001
  gamma: 0.99
  tau: 0.01
  noise_init: 1.0
  noise_end: 0.03
  noise_steps: 200000
  reset_each_batch: false
schedule:
  iterations: 150
  n_envs: 32
seed: 0
torch_threads: 1
progress_bar: false
figures: true
eval:
  runs: 100
  seed: 1000
checkpoint:
  every: 10
  save_buffer: false
logger:
  backend: csv
  project: torchrl-maf
  wandb_mode: offline
stop_after: null
resume: null
run_dir: /work/runs_lib2/maddpg_s0
