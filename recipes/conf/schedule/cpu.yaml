# CPU default: many scenarios per collector batch and a chosen update-to-data ratio, so that
# a 2-core machine learns in minutes. One iteration = n_envs scenarios flown for one episode cap
# (150 steps on paper-n8), then updates_per_batch gradient steps.
name: cpu
n_envs: 16
iterations: 200
updates_per_batch: 64
batch_size: 128           # transitions (each holds every aircraft of a scenario)
buffer_size: 40000        # transitions
lr_actor: 5.0e-4
lr_critic: 1.0e-3
tau: 0.01
gamma: 0.99        # paper 0.95; 0.99 lets the exit reward reach further back (see docs)
sigma_init: 1.0
sigma_end: 0.03
anneal_frac: 0.3          # fraction of the run over which sigma decays linearly
grad_clip: 10.0
