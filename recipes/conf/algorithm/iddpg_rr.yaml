# IDDPG-RR: IDDPG-MAF's learner (cost critic, Lagrange multiplier, CTDE) with a goal-naming
# actor over the safe-bin rule (torchrl_maf.algorithms.rule_residual): it sees the whole
# 12-bin mask, names a target heading as an offset from the rule's, and its critics judge that
# intent, with MAF-Net on the env side of it (out of the gradient).
defaults:
  - rule_residual_schema
  - /filter@_global_.filter: maf
  - _self_

name: iddpg_rr
family: rule_residual
share_params: true
centralised_critic: true
cost_critic: true
residual_deg: 180.0         # target offset from the rule's at intent 1 (180: any heading)
sigma_scale: 0.25           # exploration noise in units of the schedule's sigma
intervention_penalty: 0.0   # learning-reward charge per step the filter changed the heading
rule_weight: 1.0            # actor-loss weight of mean(intent^2): stay near the rule
actor_warmup: 10            # collected batches in which only the critics learn
bc_start: null              # policy file whose actor starts this one (rule term pulls to it)
