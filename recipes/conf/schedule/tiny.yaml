# Smoke-test sizes (tests, CI): seconds, not learning.
# Only what differs from the schedule group's typed defaults (schedule_schema: TrainSchedule).
defaults:
  - schedule_schema
  - _self_

name: tiny
n_envs: 2
iterations: 2
updates_per_batch: 2
batch_size: 8
buffer_size: 1000
lr_actor: 1.0e-3
gamma: 0.95
anneal_frac: 1.0
