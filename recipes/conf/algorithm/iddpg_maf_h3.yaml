# Ablation: IDDPG-MAF with the MAF-Net variant h3.
name: iddpg_maf_h3
share_params: true          # one actor/critic for all aircraft
centralised_critic: true    # critics see the global state and all actions (CTDE)
cost_critic: true           # cost critic + Lagrange multiplier in the actor loss
filter: maf_h3                # identity | projection | maf | maf_h1 | maf_h2 | maf_h3 | maf_full
filter_path: null         # MAF-Net checkpoint (null: the shipped one)
lagrange:
  type: dual              # dual (projected dual ascent) | pid (Stooke et al. 2020)
  lr: 0.5                 # dual step per collected batch, on the LOS-rate error
  init: 0.0
  max_value: 20.0
