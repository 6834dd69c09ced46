#!/usr/bin/env bash
# colcon-build ros_ws (h2df_msgs and the ament_python packages) inside the h2df environment.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
source env.sh
cd ros_ws
colcon --log-base log build --event-handlers console_direct- summary+ \
    --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$(command -v python)" "$@"
