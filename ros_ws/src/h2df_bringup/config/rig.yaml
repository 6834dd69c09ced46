# The h2df node graph's parameters, one section per node name (ROS 2 params-file format).
#
# `h2df rig run` and `ros2 launch h2df_bringup rig.launch.py` both start every node with
# `--ros-args --params-file rig.yaml`; what a run chooses (plant, clock, cycles, agents, force,
# reference, ports, run directory) they pass after it as `-p name:=value`, which wins over this file.
# Change a value for one run with `h2df rig run --set NODE.PARAM=VALUE`; a parameter not listed here
# keeps the node's declared default (each node's module docstring lists them all); a parameter a node
# does not have stops it with exit status 2. Each section is `/**/NODE`: the node NODE in any namespace
# (`h2df rig run --namespace /rig1`, launch's namespace:=/rig1, `ros2 run ... -r __ns:=/rig1`).

# The GRU surrogate or a replayed bag (h2df_plant plant_node), for plant:=gru | replay.
/**/plant:
  ros__parameters:
    mode: gru                 # gru | replay (the runner sets it from plant:=)
    # plant: <artifact dir>   # the GRU plant artifact; unset: the shipped one
    clock: lockstep           # lockstep | realtime
    deadline_s: 0.2           # lockstep: longest wait for the selector's actuation before holding the last one, s
    noise_std: [0.0, 0.0, 0.0, 0.0]   # output noise [IMEP bar, NOx ppm, soot mg/m3, MPRR bar/deg]
    seed: 0
    wait_for_recorder: true   # cycle 0 waits until the recorder hears every publisher (and for min_subscribers)

# The MABX bridge (h2df_mabx_bridge bridge_node), for plant:=mabx.
/**/mabx_bridge:
  ros__parameters:
    mabx_address: 127.0.0.1   # a real MABX's address (the runner: --mabx-address; else the virtual MABX)
    mabx_port: 50100          # the MABX's UDP port (a virtual MABX started by the runner gets a free one)
    local_address: 127.0.0.1  # on a bench: this computer's address on the rig network
    local_port: 50101         # where the MABX sends its cycle reports
    timeout_s: 1.0            # MABX silent this long: an ERROR on /diagnostics
    deadline_s: 0.04          # a cycle report delayed longer than this is dropped, s
    heartbeat_period_s: 0.5
    wait_for_recorder: true   # nothing forwarded (no heartbeat sent) until the recorder hears every publisher

# The virtual MABX (h2df_mabx_bridge virtual_mabx), for plant:=mabx without a real MABX.
/**/virtual_mabx:
  ros__parameters:
    address: 127.0.0.1
    port: 50100
    clock: lockstep           # lockstep | realtime
    deadline_s: 0.5           # lockstep: longest wait for a command before the base calibration runs the cycle
    seed: 0
    load_request_bar: 0.0     # a constant bench request, bar; 0: none (the reference node requests)

# The load request (h2df_bringup reference_node). The defaults are the generated validation
# load cycle of `h2df agent validate` (h2df_training.validation.ValidationConfig: 5,000 cycles, seed 2024).
/**/reference:
  ros__parameters:
    source: generated         # generated | csv | bag (the runner: --reference)
    n_cycles: 5000
    seed: 2024
    period_s: 0.0             # 0: answer each engine cycle k (with the request for k + lead_cycles)
    lead_cycles: 2            # the request for k+1 is out before engine cycle k: nobody waits for it

# The agents (h2df_agent agent_node, renamed agent_<name>); policy "" = the shipped policy of that name.
/**/agent_ppo:
  ros__parameters:
    agent: ppo
    policy: ""
    observer: ""              # "" = the plant artifact the policy was trained with

/**/agent_td3:
  ros__parameters:
    agent: td3
    policy: ""
    observer: ""

/**/agent_ppo_h2:
  ros__parameters:
    agent: ppo_h2             # the hydrogen-leaning PPO (docs/control.md)
    policy: ""
    observer: ""

# The GRU NMPC as a candidate (h2df_agent mpc_node), started for --agents ... mpc.
/**/agent_mpc:
  ros__parameters:
    agent: mpc
    model: ""                 # "" = the shipped GRU plant
    nmpc_config: ""           # "" = the public H2DF NMPC's formulation (h2df_agent.nmpc.NmpcConfig)

# The cascaded policy selector and safety shield (h2df_agent selector_node).
/**/selector:
  ros__parameters:
    agents: [ppo, td3, ppo_h2]  # cascade candidates (the runner: --agents)
    deadline_s: 0.04          # a candidate later than this after the engine cycle is late, s
    force: ""                 # "" | an agent | fallback (the runner: --force; `ros2 param set` at run time)
    observer: ""              # plant artifact of the one-step prediction; "" = the shipped GRU
    fallback_map: ""          # "" = the shipped fallback map
    refine: true              # apply the cheapest of the chosen candidate and its neighbours (docs/selector.md)
    in_model_range: [p2m]     # actuators kept within the range of the observer's data; []: none (docs/selector.md)

# The recorder (h2df_bringup recorder_node): every /h2df topic and /diagnostics into <run_dir>/bag/.
/**/recorder:
  ros__parameters:
    run_dir: runs/rig         # the runner: --out
    flush_period_s: 0.5
