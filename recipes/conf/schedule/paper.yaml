# Paper Table 1: batch 512, tau 0.01, lr 1e-4, gamma 0.95, buffer 1e5, 20,000 episodes, one
# update per environment step (one scenario at a time). About a day on a 2-core CPU.
# Only what differs from the schedule group's typed defaults (schedule_schema: TrainSchedule,
# the cpu schedule): tau 0.01, sigma 1.0 -> 0.03 and grad_clip 10 are those.
defaults:
  - schedule_schema
  - _self_

name: paper
n_envs: 1
iterations: 20000         # episodes
updates_per_batch: 150    # one per step of the 150-step episode
batch_size: 512
buffer_size: 100000
lr_actor: 1.0e-4
lr_critic: 1.0e-4
gamma: 0.95
anneal_frac: 1.0
