#!/usr/bin/env bash
# The main end-to-end job on its embedded defaults (make demo runs it inside the h2df environment):
#   1. the real engine data (Test_502) into an MCAP bag;
#   2. the shipped GRU plant model and the published MATLAB model scored on its held-back last 5 %;
#   3. the virtual engine's fidelity on the same cycles;
#   4. a short system-identification run on the virtual rig: virtual MABX + bridge over UDP, lockstep, to MCAP;
#   5. the shipped PPO and TD3 policies validated in closed loop on the GRU plant (h2df agent validate);
#   6. the main job: the node graph on the virtual rig (virtual MABX + bridge over UDP, PPO and TD3 agents, the
#      selector, the reference node with the generated 5,000-cycle validation cycle, the recorder), lockstep,
#      then the report; and for comparison the same rig and reference driven by the fallback map alone and by
#      each agent alone (--force; the agents not forced are left out of those graphs), all in one table.
# Every step writes into one run directory, printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${VIRTUAL_ENV:?source env.sh first (make demo does)}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST

data="${H2DF_DATA_DIR:?}/Test_502_NoPress.mat"
if [ ! -f "$data" ]; then
    echo "demo: $data not found; download the data (README, Data) and set H2DF_DATA_DIR" >&2
    exit 1
fi
run="runs/demo-$(date +%Y%m%d-%H%M%S)"
mkdir -p "$run"
models="$H2DF_DATA_DIR/matlab_reference_model"
plant="ros_ws/src/h2df_plant/h2df_plant/data/plant_test502"
policies="ros_ws/src/h2df_agent/h2df_agent/data/policies"
step() { echo; echo "== $*"; }

step "1/6 import $data into an MCAP bag"
h2df data import "$data" --out "$run/test502_bag"

step "2/6 the shipped GRU plant and the published MATLAB model on the held-back test part"
h2df plant eval --model "$plant" --data "$run/test502_bag" --split test --json "$run/plant_eval.json"
h2df plant import-matlab "$models/Par_2024_0008_0008_0271.mat" "$models/2024_480_to_507_GRU_normalized_post.mat" \
    --out "$run/published_plant" > "$run/published_plant.log"
h2df plant eval --model "$run/published_plant" --data "$run/test502_bag" --split test \
    --json "$run/published_plant_eval.json"

step "3/6 the virtual engine on the same cycles"
h2df engine eval --data "$run/test502_bag" --split test --json "$run/virtual_engine_eval.json"

step "4/6 system identification on the virtual rig (virtual MABX + bridge, UDP, lockstep)"
h2df rig sysid --cycles 1000 --out "$run/sysid_bag"
h2df data info "$run/sysid_bag"

step "5/6 the shipped policies in closed loop on the GRU plant, the generated 5,000-cycle validation cycle"
for algo in ppo td3; do
    h2df agent validate --policy "$policies/$algo" --plant "$plant" --reference generated \
        --json "$run/validate_${algo}_gru.json" --out "$run/validate_${algo}_gru"
done

step "6/6 the node graph on the virtual rig (the same cycle): the cascade, then the fallback map and each agent alone"
h2df rig run --plant mabx --clock lockstep --out "$run/graph/cascade"
h2df rig run --plant mabx --clock lockstep --agents ppo --force fallback --out "$run/graph/fallback"
for algo in ppo td3; do
    h2df rig run --plant mabx --clock lockstep --agents "$algo" --force "$algo" --out "$run/graph/$algo"
done

echo
echo "== summary: the same virtual rig and 5,000-cycle reference, driven by the cascade, the fallback map and each agent"
h2df rig compare "$run/graph/cascade" "$run/graph/fallback" "$run/graph/ppo" "$run/graph/td3"
echo
echo "demo finished: everything is in $run (the main job: $run/graph/cascade, report.png and metrics.json there)"
