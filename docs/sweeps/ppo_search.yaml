# An Optuna search over PPO's learning rate, epochs, the observation layout and the action mode, 16 trials.
#   h2df agent sweep --config docs/sweeps/ppo_search.yaml --out runs/sweep_ppo_search
# 16 trials of at most 500,000 steps; ASHA stops the worse ones early.
train:
  algo: ppo
  timesteps: 500000
  eval_every: 50000
search:                      # `samples` trials, each drawn by Optuna (TPE) from what the finished ones scored
  learning_rate: {loguniform: [3.0e-5, 1.0e-3]}
  ppo.n_epochs: {randint: [3, 10]}
  env.observation: {choice: [rate_aware, paper]}
  env.action: {choice: [increment, absolute]}
samples: 16
metric: bench_imep_rmse_steady_bar
mode: min
early_stopping: {grace_steps: 100000, reduction_factor: 3}
