"""The executor every h2df node spins (:func:`h2df_common.graph.run_node`): rclpy's single-threaded executor without
most of its Python per wake-up.

rclpy's ``SingleThreadedExecutor`` runs one callback per ``spin_once``: it
gathers every entity of its nodes through their callback groups, builds a new
wait set, waits, and wraps the ready callback in a task whose end triggers the
executor's own guard condition, which wakes the next wait at once; so every
message a node takes costs a second wait-set build before the executor sleeps.
In a bare lockstep relay with the graph's topology that Python is most of each
process's CPU (``bench/bench_relay.py``: docs/graph.md has the figures).

:class:`LeanExecutor` gathers its nodes' entities once (again when a node makes
or destroys one, which rclpy tells it through ``Executor.wake``), waits on a
wait set it keeps, and then runs every callback that was ready, in rclpy's
order: waitables, timers, subscriptions, guard conditions, clients, services.
Timers and subscriptions, which carry each cycle, are called directly; the rest
(the parameter services among them) go through rclpy's own handlers. It is for
nodes spun from one thread (others may make and destroy their entities) whose
callbacks are plain functions, not coroutines (every h2df node): callback groups
order nothing here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription
from rclpy.timer import Timer

Due = list[tuple[object, Callable[[object], int]]]
"""The entities a wait found ready, in the order they are served, each with the method that serves it."""


def _never() -> bool:
    """The stop predicate that never stops: every callback ready runs."""
    return False


def _usable(entity) -> bool:
    """Whether ``entity`` (a waitable, or anything with a ``handle``) is not destroyed, as rclpy's executor asks."""
    try:
        with getattr(entity, "handle", entity):
            return True
    except InvalidHandle:
        return False


class _Entities:
    """The entities of an executor's nodes, gathered once: what a wait holds, how big its wait set is, and how
    each is served when ready."""

    def __init__(self, executor: LeanExecutor) -> None:
        self.changes = executor._changes
        """The executor's count of changes when they were gathered (read first)."""
        subscriptions, timers, services, clients, guards, waitables = [], [], [], [], [], []
        for node in executor.get_nodes():
            subscriptions += filter(_usable, node.subscriptions)
            timers += filter(_usable, node.timers)
            services += filter(_usable, node.services)
            clients += filter(_usable, node.clients)
            guards += filter(_usable, node.guards)
            waitables += filter(_usable, node.waitables)
        own_guards = (executor._guard, executor._sigint_gc)
        self.guards, self.waitables = guards, waitables
        self.own_guards = {guard.handle.pointer for guard in own_guards}
        """The executor's guard conditions: triggered when entities change, and on a signal."""
        self.handles = ([entity.handle for entity in subscriptions], [entity.handle for entity in clients],
                        [entity.handle for entity in services], [entity.handle for entity in timers],
                        [entity.handle for entity in (*guards, *own_guards)])
        """What the wait set holds, by kind, in the order :meth:`LeanExecutor._fill_wait_set` adds them."""
        self.in_use = [handle for of_kind in self.handles for handle in of_kind] + [*waitables,
                                                                                   executor._context.handle]
        """What is entered (kept from being destroyed) while a wait set holds it."""
        sizes = [len(subscriptions), len(guards) + len(own_guards), len(timers), len(clients), len(services), 0]
        for waitable in waitables:
            counts = waitable.get_num_entities()
            for index, count in enumerate((counts.num_subscriptions, counts.num_guard_conditions, counts.num_timers,
                                           counts.num_clients, counts.num_services, counts.num_events)):
                sizes[index] += count
        self.wait_set_sizes = sizes
        """The wait set's arguments: how many of each kind it holds."""
        self.serve_waitable = partial(executor._run_handler, take=executor._take_waitable)
        """What serves a ready waitable."""
        self.served = [(entity.handle.pointer, entity, serve) for entities, serve in (
            (timers, executor._run_timer), (subscriptions, executor._run_subscription),
            (guards, partial(executor._run_handler, take=executor._take_guard_condition)),
            (clients, partial(executor._run_handler, take=executor._take_client)),
            (services, partial(executor._run_handler, take=executor._take_service))) for entity in entities]
        """Each entity but the waitables, in rclpy's order, with its rcl pointer and what serves it."""


class LeanExecutor(Executor):
    """A single-threaded executor that runs, after each wait, every callback ready (see the module docstring)."""

    def __init__(self, *, context=None) -> None:
        super().__init__(context=context)
        self._changes = 0
        """How many times a node or entity was added or removed: the gathered entities hold as long as it stays."""
        self._entities: _Entities | None = None
        self._wait_set = None
        self._wait_set_sizes: list[int] | None = None

    def add_node(self, node) -> bool:
        added = super().add_node(node)
        self._changes += 1
        return added

    def remove_node(self, node) -> None:
        super().remove_node(node)
        self._changes += 1

    def wake(self) -> None:
        """What a node calls once it made or destroyed an entity: gather them anew before the next wait (counted
        after the change, so that a gathering that ran meanwhile, from another thread, is not kept)."""
        self._changes += 1
        super().wake()

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """Wait for work, at most ``timeout_sec`` (``None``: until some comes), and run every callback ready then."""
        self.run_ready(timeout_sec)

    def run_ready(self, timeout_sec: float | None = None, stop: Callable[[], bool] = _never) -> int:
        """As :meth:`spin_once`; once ``stop()`` is true (asked before each callback) the callbacks not yet run are
        left for the next wait. Returns how many ran: 0 when the wait timed out or the executor was shut down.
        ``ExternalShutdownException`` when the context was shut down."""
        deadline_ns = None if timeout_sec is None or timeout_sec < 0 else time.monotonic_ns() + int(timeout_sec * 1e9)
        while True:
            if self._tasks:
                self._run_tasks()
            due = self._wait_for_due(-1 if deadline_ns is None else max(0, deadline_ns - time.monotonic_ns()))
            if due is None:
                return 0
            if due:
                return self._run_due(due, stop)
            # woken by the executor's own guard condition alone (a node or entity added or removed): wait again

    def _wait_for_due(self, timeout_ns: int) -> Due | None:
        """Wait at most ``timeout_ns`` (-1: no limit) on every entity of the nodes; what is ready then, empty when
        only the executor itself was woken, ``None`` when the wait timed out or the executor was shut down."""
        entities = self._entities
        if entities is None or entities.changes != self._changes:
            entities = self._entities = _Entities(self)
        left_ready = {guard.handle.pointer for guard in entities.guards if guard._executor_triggered}
        entered = 0
        try:   # no entity is destroyed while the wait set holds it
            try:
                for in_use in entities.in_use:
                    in_use.__enter__()
                    entered += 1
            except InvalidHandle:   # destroyed (by another thread) before its node woke the executor
                self._changes += 1
                return []
            wait_set = self._fill_wait_set(entities)
            wait_set.wait(0 if left_ready else timeout_ns)   # a guard condition left by a stop is ready already
            if self._is_shutdown:
                return None
            if not self._context.ok():
                raise ExternalShutdownException()
            due: Due = [(waitable, entities.serve_waitable) for waitable in entities.waitables
                        if waitable.is_ready(wait_set)]
            ready = left_ready.union(*(wait_set.get_ready_entities(kind)
                                       for kind in ("subscription", "timer", "service", "client", "guard_condition")))
        finally:
            for in_use in entities.in_use[:entered]:
                in_use.__exit__(None, None, None)
        due += [(entity, serve) for pointer, entity, serve in entities.served if pointer in ready]
        if due or not ready.isdisjoint(entities.own_guards):
            return due
        return None

    def _run_due(self, due: Due, stop: Callable[[], bool]) -> int:
        """Serve ``due`` in order until ``stop()``; a guard condition not served stays ready for the next wait (a
        trigger is consumed by the wait that sees it; messages, requests and timers stay ready by themselves)."""
        ran = 0
        for index, (entity, serve) in enumerate(due):
            if stop():
                for left, _ in due[index:]:
                    if isinstance(left, GuardCondition):
                        left._executor_triggered = True
                return ran
            ran += serve(entity)
        return ran

    def _fill_wait_set(self, entities: _Entities):
        """The kept wait set (made anew when it would hold a different number of entities), holding ``entities``."""
        if entities.wait_set_sizes != self._wait_set_sizes:
            self._wait_set = _rclpy.WaitSet(*entities.wait_set_sizes, self._context.handle)
            self._wait_set_sizes = entities.wait_set_sizes
        wait_set = self._wait_set
        wait_set.clear_entities()
        subscriptions, clients, services, timers, guards = entities.handles
        for handle in subscriptions:
            wait_set.add_subscription(handle)
        for handle in clients:
            wait_set.add_client(handle)
        for handle in services:
            wait_set.add_service(handle)
        for handle in timers:
            wait_set.add_timer(handle)
        for handle in guards:
            wait_set.add_guard_condition(handle)
        for waitable in entities.waitables:
            waitable.add_to_wait_set(wait_set)
        return wait_set

    @staticmethod
    def _run_timer(timer: Timer) -> int:
        """Call ``timer``'s callback unless it was cancelled or destroyed since the wait; how many ran (0 or 1)."""
        try:
            with timer.handle:
                if not timer.handle.is_timer_ready():
                    return 0
                timer.handle.call_timer()
        except InvalidHandle:
            return 0
        timer.callback()
        return 1

    @staticmethod
    def _run_subscription(subscription: Subscription) -> int:
        """Take one message and call ``subscription``'s callback with it; how many ran (0 if none was there or the
        subscription was destroyed since the wait)."""
        try:
            with subscription.handle:
                taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
        except InvalidHandle:
            return 0
        if taken is None:
            return 0
        if subscription._callback_type is Subscription.CallbackType.MessageOnly:
            subscription.callback(taken[0])
        else:
            subscription.callback(*taken)
        return 1

    def _run_handler(self, entity, take: Callable) -> int:
        """Serve ``entity`` through rclpy's handler (``take`` one of the executor's ``_take_*``): 1, or what the
        callback raised."""
        handler = self._make_handler(entity, None, take)
        handler()
        if handler.exception() is not None:
            raise handler.exception()
        return 1

    def _run_tasks(self) -> None:
        """Run the tasks made for this executor (``create_task``, a future's done callbacks) that wait to run."""
        with self._tasks_lock:
            tasks = list(self._tasks)
        for task, _, _ in tasks:
            if not task.executing() and not task.done():
                task()
        with self._tasks_lock:
            self._tasks = [entry for entry in self._tasks if not entry[0].done()]
