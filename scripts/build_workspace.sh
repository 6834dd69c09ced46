#!/usr/bin/env bash
# colcon-build ros_ws (h2df_msgs and the ament_python packages) inside the h2df environment.
# --symlink-install: the installed Python modules are links to ros_ws/src, so editing a module needs
# no rebuild; adding an executable, a message or a launch/config file does (make setup does it).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
source env.sh
cd ros_ws
colcon --log-base log build --symlink-install --event-handlers console_direct- summary+ \
    --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$(command -v python)" "$@"
