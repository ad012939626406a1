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
lagrange:
  type: dual              # dual (projected dual ascent) | pid (Stooke et al. 2020)
  lr: 0.5                 # dual: step per collected batch, on the LOS-rate error
  init: 0.0               # dual: starting lambda
  kp: 0.05                # pid: proportional gain (on the EMA of the error)
  ki: 0.01                # pid: integral gain
  kd: 0.05                # pid: derivative gain (rising cost only)
  ema_alpha: 0.1          # pid: smoothing of the error and of the cost
  delay: 10               # pid: updates back for the derivative
  max_value: 20.0         # both: upper bound of lambda
