# The hydrogen-leaning PPO (the cascade's third agent, docs/control.md): the shipped design with a tenfold effort
# weight on the diesel injector, so that it carries the load with hydrogen, the fast injector, and keeps the diesel
# low. `make policies` trains it with `h2df agent train --algo ppo --config docs/policies/ppo_h2.yaml`.
env:
  objective:
    r_actuators: [0.1, 0.01, 0.01, 0.0]
