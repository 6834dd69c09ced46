# Source this file from bash to work with h2df:   source env.sh
# It activates the Python venv (.venv), the ROS 2 Jazzy underlay (the PyPI
# wheels in the venv, or an apt install chosen at `make setup ROS_UNDERLAY=...`),
# the h2df workspace overlay (ros_ws/install), and keeps DDS on this machine.

H2DF_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
export H2DF_ROOT

if [ ! -x "$H2DF_ROOT/.venv/bin/python" ]; then
    echo "h2df: no .venv in $H2DF_ROOT; run 'make setup' first" >&2
    return 1
fi

# An apt install of ROS 2 Jazzy, when setup recorded one; else the wheels in the venv.
if [ -f "$H2DF_ROOT/.venv/h2df-ros-underlay" ]; then
    # shellcheck disable=SC1090
    source "$(cat "$H2DF_ROOT/.venv/h2df-ros-underlay")/setup.bash"
fi

# shellcheck disable=SC1091
source "$H2DF_ROOT/.venv/bin/activate"

if [ ! -f "$H2DF_ROOT/.venv/h2df-ros-underlay" ]; then
    # The ROS 2 wheels install their share/ and lib/ into the venv prefix.
    export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
    export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
    # What ros_wheels_bootstrapper would otherwise do by re-executing every Python process.
    _h2df_ld="$VIRTUAL_ENV/lib"
    for _d in "$VIRTUAL_ENV"/lib/python3.11/site-packages/ros_*.libs; do
        [ -d "$_d" ] && _h2df_ld="$_h2df_ld:$_d"
    done
    export LD_LIBRARY_PATH="$_h2df_ld${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
    unset _h2df_ld _d
fi

if [ -f "$H2DF_ROOT/ros_ws/install/local_setup.bash" ]; then
    # colcon's scripts read unset variables; keep a caller's `set -u` from tripping on them.
    case $- in *u*) _h2df_nounset=1; set +u ;; esac
    # shellcheck disable=SC1091
    source "$H2DF_ROOT/ros_ws/install/local_setup.bash"
    [ -n "${_h2df_nounset:-}" ] && set -u
    unset _h2df_nounset
fi

# DDS stays on this machine, no packet leaves it: Fast DDS over UDP on 127.0.0.1 only, no shared memory, and a dead
# process dropped after 2 s (h2df_common/data/fastdds.xml says why); ROS's own LOCALHOST range until then, and with
# another middleware than Fast DDS.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
eval "$(python -m h2df_common.dds 2>/dev/null)"
# The engine data folder, unless the user points elsewhere: the user folder that `h2df data fetch` fills if it
# holds the data, else ../shared/data/h2df_engine beside the repository (h2df_training.data_files).
export H2DF_DATA_DIR="${H2DF_DATA_DIR:-$(python -m h2df_training.data_files)}"
