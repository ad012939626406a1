# CPU default: many scenarios per collector batch and a chosen update-to-data ratio, so that
# a 2-core machine learns in minutes. One iteration = n_envs scenarios flown for one episode cap
# (150 steps on paper-n8), then updates_per_batch gradient steps.
# This schedule is the schedule group's typed defaults (schedule_schema:
# torchrl_maf.training.config.TrainSchedule, whose docstring explains each key and its range;
# gamma 0.99 rather than the paper's 0.95 lets the exit reward reach further back, see docs);
# `torchrl-maf train --cfg job` prints them.
defaults:
  - schedule_schema
  - _self_
