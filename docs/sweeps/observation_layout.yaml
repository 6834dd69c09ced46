# The one choice the shipped-design sweep left open: the observation layout (rate_aware, the default, or the paper's
# 16 values), with increments (the shipped action mode), three seeds each, PPO on the shipped plant, trained three
# times longer than in docs/sweeps/shipped_design.yaml. The results are in docs/sweeps/observation_layout/ and
# docs/control.md ("The choices, with their spread over seeds").
#   h2df agent sweep --config docs/sweeps/observation_layout.yaml --out runs/sweep_observation_layout
# 6 trials of 1,000,000 steps, one trial per core: about 10 minutes on 2 cores.
train:
  algo: ppo
  timesteps: 1000000
  eval_every: 100000
grid:
  seed: [0, 1, 2]
  env.observation: [rate_aware, paper]
metric: bench_imep_rmse_bar
mode: min
validation:
  references:
    generated: generated
    bench: docs/load_cycles/bench_cycle.csv
