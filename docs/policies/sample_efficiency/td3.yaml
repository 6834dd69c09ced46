timesteps: 120000
eval_every: 12000
eval_episodes: 4
