# A user's own batch process (docs/examples/heated_tank.py), small run sizes as quick.yaml.
# Run: PYTHONPATH=docs/examples ILCIRL_PLANT_MODULES=heated_tank \
#        .venv/bin/ilcirl run --config docs/examples/heated_tank.yaml
name: heated_tank
seed: 0
plant:
  kind: heated_tank   # the kind docs/examples/heated_tank.py registers
  T_sp: 333.0         # K at T_f
  T_max: 335.0        # K, every step
time:
  horizon: 60.0       # min
  steps: 40           # 1.5 min per step
  rk4_substeps: 10    # 9 s sub-steps; the jacket's time constant is about 25 s
disturbance:
  offset: -5.0        # K: the hall is 5 K colder than the model assumes
  v: 0.3              # K², within-batch
  w: 0.4              # K², batch to batch (Eq. 9's walk)
  m: 0.01             # K², both thermometers
  n: 0.0025           # K², the end-of-batch reading
ltv:
  validation_batches: 4
  sigma_u: 0.1        # kW, the validation's input perturbation
  sigma_d: 1.0        # K, its disturbance perturbation
ilc:
  batches: 8
  P0_scale: 25.0      # K² per step: the prior of the unknown hall deviation (5 K std)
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
