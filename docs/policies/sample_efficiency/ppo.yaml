timesteps: 500000
eval_every: 50000
eval_episodes: 4
