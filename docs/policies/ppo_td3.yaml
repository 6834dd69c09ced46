# PPO's and TD3's reward (docs/control.md, "The hydrogen change weight 0.4"): the shipped design with the change
# weight of DOI H2 0.4 instead of 0.3, so that on the virtual engine, where the policies answer the engine's own
# cycle-to-cycle scatter, neither moves the hydrogen injector more than an eighth of its rate limit per cycle.
# `make policies` trains both with `h2df agent train --algo ppo|td3 --config docs/policies/ppo_td3.yaml`.
env:
  objective:
    c_change: [0.05, 0.01, 0.01, 0.4]
