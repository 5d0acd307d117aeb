# docs/examples/fedbatch_reactor.py, small run sizes as quick.yaml. Run:
#   PYTHONPATH=docs/examples ILCIRL_PLANT_MODULES=fedbatch_reactor \
#     .venv/bin/ilcirl run --config docs/examples/fedbatch_reactor.yaml
name: fedbatch_reactor
seed: 0
plant:
  kind: fedbatch_reactor
  r_max: 0.8
  cB_max: 0.6
time:
  horizon: 120.0      # min
  steps: 40           # 3 min per step
  rk4_substeps: 5     # 0.6 min sub-steps; fastest time constant ~ several min
disturbance:
  offset: [-8.0, 10.0]     # %: B feed 8 % weaker, catalyst 10 % more active than modelled
  v: [1.0, 0.5]            # %², within-batch
  w: [0.5, 0.3]            # %², batch to batch
  m: [0.01, 0.04, 0.01]    # L², mol², mol²: V, n_A, n_B online
  n: [0.0025]              # mol²: n_C from the lab
ltv:
  validation_batches: 4
  sigma_u: 0.1             # L/min, both feeds: the validation's input perturbation
  sigma_d: 1.0             # %, both disturbances
ilc:
  batches: 8
  P0_scale: 25.0           # %² per step, both disturbances: the prior (5 % std)
pretrain:
  episodes: 4
  bc_batches: 6
  bc_epochs: 100
online:
  episodes: 6
  eval_every: 3
  eval_episodes: 2
  continuation_episodes: 2
ppo:
  n_steps: 120
  batch_size: 40
  n_epochs: 2
