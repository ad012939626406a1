# Smoke-test sizes (tests, CI): seconds, not learning.
name: tiny
n_envs: 2
iterations: 2
updates_per_batch: 2
batch_size: 8
buffer_size: 1000
lr_actor: 1.0e-3
lr_critic: 1.0e-3
tau: 0.01
gamma: 0.95
sigma_init: 1.0
sigma_end: 0.03
anneal_frac: 1.0
grad_clip: 10.0
