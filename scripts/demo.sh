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
# Steps 1 to 3 need the public engine data (`h2df data fetch`); without it the first line says they are
# skipped, and steps 4 to 6, which need none, run. Every step writes into one run directory, printed at the end.
#
# usage: scripts/demo.sh [RUN_DIR]   (default runs/demo-TIME; it must not exist)
#   DEMO_QUICK=1   a few hundred cycles per step instead of 1,000 (sysid) and 5,000: a check that all of it runs
set -euo pipefail
run="${1:+$(realpath -m "$1")}"
cd "$(dirname "$0")/.."
: "${VIRTUAL_ENV:?source env.sh first (make demo does)}"
eval "$(python -m h2df_common.dds)"   # DDS on loopback, as env.sh puts it

have_data=1
data_dir="$(python -m h2df_training.data_files)" || have_data=0
if [ "$have_data" = 0 ]; then
    echo "demo: no engine data in $data_dir, so skipping steps 1-3 (data import, plant and published-model" \
         "evaluation, virtual engine fidelity); \`h2df data fetch\` downloads it"
fi
run="${run:-runs/demo-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$(dirname "$run")"
mkdir "$run"
plant="ros_ws/src/h2df_plant/h2df_plant/data/plant_test502"
policies="ros_ws/src/h2df_agent/h2df_agent/data/policies"
if [ "${DEMO_QUICK:-0}" = 1 ]; then
    sysid_cycles=200
    cycles=300
else
    sysid_cycles=1000
    cycles=5000
fi
step() { echo; echo "== $*"; }

if [ "$have_data" = 1 ]; then
    data="$data_dir/Test_502_NoPress.mat"
    models="$data_dir/matlab_reference_model"

    step "1/6 import $data into an MCAP bag"
    h2df data import "$data" --out "$run/test502_bag"

    step "2/6 the shipped GRU plant and the published MATLAB model on the held-back test part"
    h2df plant eval --model "$plant" --data "$run/test502_bag" --split test --json "$run/plant_eval.json"
    h2df plant import-matlab "$models/Par_2024_0008_0008_0271.mat" \
        "$models/2024_480_to_507_GRU_normalized_post.mat" --out "$run/published_plant" > "$run/published_plant.log"
    h2df plant eval --model "$run/published_plant" --data "$run/test502_bag" --split test \
        --json "$run/published_plant_eval.json"

    step "3/6 the virtual engine on the same cycles"
    h2df engine eval --data "$run/test502_bag" --split test --json "$run/virtual_engine_eval.json"
fi

step "4/6 system identification on the virtual rig (virtual MABX + bridge, UDP, lockstep)"
h2df rig sysid --cycles "$sysid_cycles" --out "$run/sysid_bag"
h2df data info "$run/sysid_bag"

step "5/6 the shipped policies in closed loop on the GRU plant, $cycles cycles of the generated validation cycle"
echo "{\"n_cycles\": $cycles}" > "$run/validation_config.json"
for algo in ppo td3; do
    h2df agent validate --policy "$policies/$algo" --plant "$plant" --reference generated \
        --config "$run/validation_config.json" --json "$run/validate_${algo}_gru.json" --out "$run/validate_${algo}_gru"
done

step "6/6 the node graph on the virtual rig (the same cycle): the cascade, then the fallback map and each agent alone"
graph=(h2df rig run --plant mabx --clock lockstep --cycles "$cycles")
"${graph[@]}" --out "$run/graph/cascade"
"${graph[@]}" --agents ppo --force fallback --out "$run/graph/fallback"
for algo in ppo td3; do
    "${graph[@]}" --agents "$algo" --force "$algo" --out "$run/graph/$algo"
done

echo
echo "== summary: the same virtual rig and $cycles-cycle reference, driven by the cascade, the fallback map and each agent"
h2df rig compare "$run/graph/cascade" "$run/graph/fallback" "$run/graph/ppo" "$run/graph/td3"
echo
echo "demo finished: everything is in $run (the main job: $run/graph/cascade, report.png and metrics.json there)"
