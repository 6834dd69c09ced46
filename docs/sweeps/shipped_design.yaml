# The shipped agents' design choices, each with its spread over seeds: the observation layout (rate_aware, the
# default, or the paper's 16 values) and the action mode (increments of the last applied actuation, the default,
# or the paper's absolute actions), three seeds each, PPO on the shipped plant, scored on the bench-shaped load
# cycle's IMEP RMSE; also reported: steady-state and transient RMSE, the H2 injection's travel, hard-limit cycles.
# The results are in docs/sweeps/shipped_design/ and docs/control.md ("The choices, with their spread over seeds").
#   h2df agent sweep --config docs/sweeps/shipped_design.yaml --out runs/sweep_shipped_design
# 12 trials of 300,000 steps (the shipped PPO trained 3,000,000), one trial per core: about 10 minutes on 2 cores.
train:
  algo: ppo
  timesteps: 300000
  eval_every: 50000
grid:
  seed: [0, 1, 2]
  env.observation: [rate_aware, paper]
  env.action: [increment, absolute]
metric: bench_imep_rmse_bar
mode: min
validation:
  references:
    generated: generated
    bench: docs/load_cycles/bench_cycle.csv
