# Paper Table 1: batch 512, tau 0.01, lr 1e-4, gamma 0.95, buffer 1e5, 20,000 episodes, one
# update per environment step (one scenario at a time). About a day on a 2-core CPU.
name: paper
n_envs: 1
iterations: 20000         # episodes
updates_per_batch: 150    # one per step of the 150-step episode
batch_size: 512
buffer_size: 100000
lr_actor: 1.0e-4
lr_critic: 1.0e-4
tau: 0.01
gamma: 0.95
sigma_init: 1.0
sigma_end: 0.03
anneal_frac: 1.0
grad_clip: 10.0
