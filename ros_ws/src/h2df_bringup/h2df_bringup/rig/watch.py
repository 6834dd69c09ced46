"""What the runner sees of the running graph, from a small rclpy node of its own: nodes and endpoints coming up,
their parameters, the recorder's status, engine cycles and decisions.

Readiness comes from the ROS graph and from what the nodes say on it, never
from files: a node is up when the graph lists its node and every endpoint it
makes (:meth:`GraphWatch.is_up`); the recorder hears the graph when its
subscriptions matched every publisher the graph lists on its topics
(:meth:`GraphWatch.recorder_unmatched`, from its
:class:`~h2df_common.recorder_status.RecorderStatus`), and it has made a
message safe in its bag when its status counts it (:meth:`GraphWatch.recorded`).
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from h2df_msgs.msg import EngineCycle, SelectorStatus
from h2df_common.diagnostics import values_of
from h2df_common.executor import LeanExecutor
from h2df_common.graph import CYCLE_QOS, DIAGNOSTICS_QOS_DEPTH, create_subscription
from h2df_common.recorder_status import DIAGNOSTIC_NAME as RECORDER_DIAGNOSTIC
from h2df_common.recorder_status import RecorderStatus
from h2df_common.topics import DIAGNOSTICS_TOPIC, ENGINE_CYCLE_TOPIC, SELECTOR_STATUS_TOPIC
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.context import Context
from rclpy.parameter import parameter_value_to_python

from h2df_bringup.rig.plan import NodeLaunch


class GraphWatch:
    """The runner's own ROS node: what it sees of the graph (nodes, endpoints, parameters, the recorder's status)
    and of the run (engine cycles, decisions).

    Its callbacks run in a thread of their own, so that it keeps up with a
    lockstep run at full speed whatever the runner does meanwhile.
    """

    def __init__(self, context: Context, namespace: str = "") -> None:
        """Its node ``h2df_rig`` in the graph's ``namespace`` (empty: the root), where it resolves every name."""
        self.node = rclpy.create_node("h2df_rig", namespace=namespace or "/", context=context)
        self.executor = LeanExecutor(context=context)
        self.executor.add_node(self.node)
        self.cycles_seen = 0
        """Engine cycles received (the progress of the run)."""
        self.last_cycle: int | None = None
        """The newest engine cycle's number."""
        self.last_answered: int | None = None
        """The newest engine cycle the selector answered (``SelectorStatus.answers_cycle``)."""
        self.statuses_seen = 0
        """Selector decisions received."""
        self.chosen: Counter[str] = Counter()
        """Selector decisions received per chosen source (an agent's name, ``fallback``, ``hold``)."""
        self.first_cycle_s: float | None = None
        """When the first engine cycle arrived (monotonic clock)."""
        self.last_cycle_s = 0.0
        """When the newest engine cycle arrived (monotonic clock)."""
        self.recorder_status: RecorderStatus | None = None
        """The recorder's newest status (None before the first)."""
        self.listening = False
        """Whether it subscribes to the engine cycles and decisions yet (:meth:`listen`)."""
        create_subscription(self.node, DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, DIAGNOSTICS_QOS_DEPTH)
        self._thread = threading.Thread(target=self.executor.spin, name="h2df_rig_watch", daemon=True)
        self._thread.start()

    def listen(self) -> None:
        """Subscribe to the engine cycles and the selector's decisions (once; later calls do nothing)."""
        if not self.listening:
            create_subscription(self.node, EngineCycle, ENGINE_CYCLE_TOPIC, self._on_cycle, CYCLE_QOS)
            create_subscription(self.node, SelectorStatus, SELECTOR_STATUS_TOPIC, self._on_status, CYCLE_QOS)
            self.listening = True

    def _on_cycle(self, cycle: EngineCycle) -> None:
        self.last_cycle_s = time.monotonic()
        if self.first_cycle_s is None:
            self.first_cycle_s = self.last_cycle_s
        self.cycles_seen += 1
        self.last_cycle = cycle.cycle if self.last_cycle is None else max(self.last_cycle, cycle.cycle)

    def _on_status(self, status: SelectorStatus) -> None:
        self.statuses_seen += 1
        self.chosen[status.chosen] += 1
        self.last_answered = status.answers_cycle if self.last_answered is None else max(
            self.last_answered, status.answers_cycle)

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        if not array.status:
            return
        if array.status[0].name == RECORDER_DIAGNOSTIC:
            self.recorder_status = RecorderStatus.from_values(values_of(array))

    def is_up(self, launch: NodeLaunch, stale: frozenset[tuple[int, ...]] = frozenset()) -> bool:
        """Whether ``launch``'s node is in the graph with every subscription and publisher it makes.

        Endpoints whose GID is in ``stale`` (:meth:`endpoint_gids` of a killed
        process, which DDS lists for a while after its death) do not count.
        """
        if (launch.name, self.node.get_namespace()) not in self.node.get_node_names_and_namespaces():
            return False
        return (all(self._has_endpoint(self.node.get_subscriptions_info_by_topic(t), launch.name, stale)
                    for t in launch.subscribes)
                and all(self._has_endpoint(self.node.get_publishers_info_by_topic(t), launch.name, stale)
                        for t in launch.publishes))

    def _has_endpoint(self, infos, name: str, stale: frozenset[tuple[int, ...]]) -> bool:
        return any(self._ours(info, name) and tuple(info.endpoint_gid) not in stale for info in infos)

    def _ours(self, info, name: str) -> bool:
        """Whether the endpoint ``info`` is node ``name``'s of this graph's namespace."""
        return info.node_name == name and info.node_namespace == self.node.get_namespace()

    def endpoint_gids(self, launch: NodeLaunch) -> frozenset[tuple[int, ...]]:
        """The GIDs of the endpoints that node ``launch.name`` has in the graph now on its topics."""
        infos = [*(i for t in launch.subscribes for i in self.node.get_subscriptions_info_by_topic(t)),
                 *(i for t in launch.publishes for i in self.node.get_publishers_info_by_topic(t))]
        return frozenset(tuple(info.endpoint_gid) for info in infos if self._ours(info, launch.name))

    def subscriber_count(self, topic: str) -> int:
        """Subscriptions of ``topic`` in the graph, this node's own included."""
        return self.node.count_subscribers(topic)

    def recorder_unmatched(self) -> dict[str, tuple[int, int]] | None:
        """Recorded topics on which the graph lists more publishers than the recorder's subscription matched:
        topic -> (matched, in the graph); empty when it hears every publisher, None before its first status."""
        status = self.recorder_status
        if status is None:
            return None
        return status.unmatched({topic: self.node.count_publishers(topic) for topic in status.matched})

    def recorded(self, topic: str) -> int | None:
        """Messages of ``topic`` the recorder made safe in its bag, as of its newest status (None: not known)."""
        status = self.recorder_status
        return None if status is None else status.recorded.get(self.node.resolve_topic_name(topic))

    def parameters(self, name: str, timeout_s: float = 10.0) -> dict[str, object]:
        """Every parameter of node ``name`` with its value now, asked through its parameter services."""
        listing = self._call(ListParameters, f"{name}/list_parameters", ListParameters.Request(), timeout_s)
        names = sorted(listing.result.names)
        values = self._call(GetParameters, f"{name}/get_parameters", GetParameters.Request(names=names), timeout_s)
        return {n: parameter_value_to_python(v) for n, v in zip(names, values.values)}

    def _call(self, service_type, service: str, request, timeout_s: float):
        client = self.node.create_client(service_type, service)
        try:
            answered = threading.Event()
            if client.wait_for_service(timeout_sec=timeout_s):
                future = client.call_async(request)
                future.add_done_callback(lambda _: answered.set())
                if answered.wait(timeout_s) and future.result() is not None:
                    return future.result()
            raise TimeoutError(f"{service} did not answer within {timeout_s} s")
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        """Stop the callback thread and destroy the node."""
        self.executor.shutdown()
        self._thread.join()
        self.node.destroy_node()
