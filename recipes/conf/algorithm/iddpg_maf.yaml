# IDDPG-MAF, the paper's method: the cost critic behind the MAF-Net filter.
# Typed by the ddpg family's schema (torchrl_maf.algorithms.DDPGLagrangianConfig): a key or
# type it does not know fails when the config is composed. The filter is its own group:
# this algorithm's default is maf; swap it with filter=NAME (e.g. filter=maf_h1).
defaults:
  - ddpg_schema
  - /filter@_global_.filter: maf
  - _self_

name: iddpg_maf
family: ddpg
share_params: true          # one actor/critic for all aircraft
centralised_critic: true    # critics see the global state and all actions (CTDE)
cost_critic: true           # cost critic + Lagrange multiplier in the actor loss
n_steps: 1                  # critic targets over n steps per aircraft (1: TD(0), the paper's)
detour_weight: 1.0           # loss weight of aircraft-steps with no desired heading (1: plain mean)
# lagrange (the multiplier, with cost_critic): LagrangeConfig's defaults (dual ascent or
# PID; torchrl_maf/algorithms/ddpg.py explains each key), e.g. algorithm.lagrange.type=pid
