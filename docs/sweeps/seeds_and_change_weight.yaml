# PPO's actuator-change weight (c_change: doi_main, p2m, soi_main, doi_h2), three seeds each, scored on the
# bench-shaped load cycle's IMEP RMSE; also reported: steady-state RMSE, the H2 injection's travel, hard-limit cycles.
#   h2df agent sweep --config docs/sweeps/seeds_and_change_weight.yaml --out runs/sweep_change_weight
# 9 trials of 1,000,000 steps, one trial per core.
train:                       # every trial: TrainConfig overrides, as in `h2df agent train --config`
  algo: ppo
  timesteps: 1000000
  eval_every: 100000
grid:                        # every combination once: 3 x 3 trials
  seed: [0, 1, 2]
  env.objective.c_change:
    - [0.05, 0.01, 0.01, 0.3]      # the default
    - [0.2, 0.01, 0.01, 0.2]
    - [0.01, 0.01, 0.01, 0.01]
metric: bench_imep_rmse_bar  # <reference>_<score>: see docs/sweeps.md
mode: min
early_stopping:              # ASHA on the learning curve's mean return
  grace_steps: 300000        # none stops before; at 300k and 600k steps those below the better half stop
  reduction_factor: 2
validation:
  references:
    generated: generated     # the generated 5,000-cycle validation cycle
    bench: docs/load_cycles/bench_cycle.csv
