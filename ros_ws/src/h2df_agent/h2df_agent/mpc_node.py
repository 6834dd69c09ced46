"""The NMPC node: the GRU NMPC baseline answering each engine cycle k with its candidate actuation for cycle k+1.

``ros2 run h2df_agent mpc_node --ros-args -r __node:=agent_mpc`` is the agent node (``h2df_agent.agent_node``: the
same topics, messages, cycle pairing, resynchronisation, fault injection and diagnostics) with the GRU NMPC of
``h2df_agent.nmpc`` in place of a policy, so that the selector can cascade over it like over any agent. Parameters:

- ``agent``: the agent's name (default ``mpc``), in every candidate and the diagnostics name
  ``h2df_agent: agent_<agent>``.
- ``model``: the GRU plant artifact the NMPC predicts with and observes the engine through; ``""`` takes the
  shipped plant (on which the shipped policies were trained).
- ``nmpc_config``: a YAML or JSON file of ``NmpcConfig`` settings overriding its defaults (the public H2DF NMPC's
  formulation: horizon 3, 3 Gauss-Newton SQP iterations), the same file ``h2df agent validate --controller mpc
  --nmpc-config FILE`` reads; ``""``: the defaults.
- ``fault``, ``fault_delay_s``, ``fault_start_cycle``: as the agent node's.

Its ``compute_time_us`` is the observer step and the solve. The diagnostics add the solver, the solves per return
status and the last solve's status, iterations and time. A bad parameter, artifact or settings file is reported in
one line and the node exits with status 2 before subscribing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import pathlib
import sys
from collections.abc import Iterator

from h2df_common.config import load_config
from h2df_common.graph import declare_parameter, run_node
from h2df_plant.gru import DEFAULT_PLANT_DIR, load_plant

from h2df_agent.agent_core import Controller, NmpcController
from h2df_agent.agent_node import AgentNode
from h2df_agent.nmpc import GruNmpc, NmpcConfig


def read_nmpc_config(path: str | pathlib.Path) -> NmpcConfig:
    """``NmpcConfig`` with the settings of the YAML 1.2 or JSON mapping in ``path`` (``""``: the defaults), read as
    ``h2df agent validate --nmpc-config`` reads it.

    ``FileNotFoundError`` for a missing file, ``ValueError`` naming the file
    and the setting for anything wrong in it.
    """
    if not str(path):
        return NmpcConfig()
    if not pathlib.Path(path).is_file():
        raise FileNotFoundError(f"parameter nmpc_config: {path} does not exist; give a YAML or JSON file of "
                                "NmpcConfig settings (h2df_agent.nmpc), or leave it empty for the defaults")
    return load_config(NmpcConfig(), path)


@contextlib.contextmanager
def c_stdout_silenced() -> Iterator[None]:
    """Send what C code writes to standard output inside the block to /dev/null.

    qpOASES prints its licence banner on standard output whenever CasADi
    builds a QP solver, and no solver option turns that off (``printLevel``
    only quiets its iterations): without this, the banner would open every
    NMPC node's log.
    """
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    libc.fflush(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
        yield
    finally:
        libc.fflush(None)   # what C buffered inside the block goes to /dev/null, not to the log afterwards
        os.dup2(saved, 1)
        os.close(saved)


class MpcNode(AgentNode):
    """The agent node with the GRU NMPC as its controller."""

    DEFAULT_AGENT = "mpc"

    def make_controller(self) -> tuple[Controller, str]:
        """The NMPC of parameters ``model`` and ``nmpc_config``, with the model's directory (the artifact it runs)."""
        model = declare_parameter(self, "model", "", "GRU plant artifact the NMPC predicts with (and its state "
                                                     "observer); empty: the shipped plant")
        config_file = declare_parameter(self, "nmpc_config", "", "YAML or JSON file overriding NmpcConfig settings "
                                                                 "(h2df_agent.nmpc); empty: the public H2DF NMPC's")
        config = read_nmpc_config(config_file)
        model_dir = pathlib.Path(model) if model else DEFAULT_PLANT_DIR
        plant = load_plant(model_dir)
        with c_stdout_silenced():
            nmpc = GruNmpc(plant, config)
        return NmpcController(nmpc), str(model_dir)


def main(args: list[str] | None = None) -> None:
    run_node(MpcNode, args)


if __name__ == "__main__":
    main()
