# Ablation: IDDPG-MAF with the MAF-Net variant h2.
name: iddpg_maf_h2
share_params: true          # one actor/critic for all aircraft
centralised_critic: true    # critics see the global state and all actions (CTDE)
cost_critic: true           # cost critic + Lagrange multiplier in the actor loss
filter: maf_h2                # identity | projection | maf | maf_h1 | maf_h2 | maf_h3 | maf_full
filter_path: null         # MAF-Net checkpoint (null: the shipped one)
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
