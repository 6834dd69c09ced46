"""Namespaces: every topic name is relative, so `--namespace` puts a whole graph under it and two rigs run side by
side on one DDS domain; bag readers find a topic under whichever namespace it was recorded, and refuse a bag that
holds it under two."""

from __future__ import annotations

import json
import subprocess

import pytest
from h2df_common.bag import BagWriter, bag_message_counts, read_messages
from h2df_common.topics import ENGINE_CYCLE_TOPIC, MESSAGE_TYPES, find_recorded, resolved
from h2df_training.report import missing_cycles, read_run

from ros_processes import H2DF, wait_until
from test_report import engine_cycle

CYCLES = 120


def rig_run(run_dir, *options: str) -> subprocess.Popen:
    """``h2df rig run --cycles CYCLES --out run_dir OPTIONS`` as its own process, its output in ``run_dir.log``."""
    log = open(f"{run_dir}.log", "w")
    return subprocess.Popen([H2DF, "rig", "run", "--cycles", str(CYCLES),
                             "--out", str(run_dir), *options], stdout=log, stderr=subprocess.STDOUT)


@pytest.mark.graph
def test_two_namespaced_graphs_run_side_by_side_on_one_domain_and_a_bag_of_one_replays(tmp_path):
    rigs = {"/rig1": ("--plant", "gru"), "/rig2": ("--plant", "mabx")}
    runs = {namespace: tmp_path / namespace.strip("/") for namespace in rigs}
    processes = {namespace: rig_run(runs[namespace], "--namespace", namespace, *options)
                 for namespace, options in rigs.items()}
    assert wait_until(lambda: all(p.poll() is not None for p in processes.values()), 900.0)
    for namespace, process in processes.items():
        assert process.returncode == 0, open(f"{runs[namespace]}.log").read()
        bag = runs[namespace] / "bag"
        assert set(bag_message_counts(bag)) == {resolved(topic, namespace) for topic in MESSAGE_TYPES}
        run = read_run(bag)   # by the relative names
        assert run.cycle.tolist() == list(range(CYCLES)) and missing_cycles(run) == {}
        nodes = json.loads((runs[namespace] / "config.json").read_text())["nodes"]
        assert all(f"__ns:={namespace}" in node["command"] for node in nodes.values())

    # The bag recorded under /rig1, replayed in the root namespace: the readers take its topics by their base name.
    replay = rig_run(tmp_path / "replay", "--plant", "replay", "--bag", str(runs["/rig1"] / "bag"))
    assert replay.wait(600.0) == 0, open(f"{tmp_path / 'replay'}.log").read()
    replayed = read_run(tmp_path / "replay" / "bag")
    assert replayed.cycle.tolist() == list(range(CYCLES))
    assert replayed.outputs.tolist() == read_run(runs["/rig1"] / "bag").outputs.tolist()


def test_a_topic_is_found_under_any_namespace_and_a_bag_with_two_is_refused(tmp_path):
    names = ["/rig1/h2df/engine_cycle", "/rig1/diagnostics", "/other/h2df/engine_cycle_raw"]
    assert find_recorded(names, ENGINE_CYCLE_TOPIC) == "/rig1/h2df/engine_cycle"
    assert find_recorded(names, "/h2df/engine_cycle") == "/rig1/h2df/engine_cycle"   # a root name: its base name
    assert find_recorded(names, "h2df/reference") is None
    with BagWriter(tmp_path / "bag") as bag:
        for namespace in ("/rig1", "/rig2"):
            topic = resolved(ENGINE_CYCLE_TOPIC, namespace)
            bag.add_topic(topic, MESSAGE_TYPES[ENGINE_CYCLE_TOPIC])
            bag.write(topic, 1, engine_cycle(int(namespace[-1]), 6.0, 500.0, 0.3, 40.0))
    with pytest.raises(ValueError, match="holds h2df/engine_cycle under several namespaces "
                                         r"\(/rig1/h2df/engine_cycle, /rig2/h2df/engine_cycle\)"):
        list(read_messages(tmp_path / "bag", [ENGINE_CYCLE_TOPIC]))
    assert [(t, m.cycle) for t, _, m in read_messages(tmp_path / "bag", ["/rig2/h2df/engine_cycle"])] == [
        ("/rig2/h2df/engine_cycle", 2)]
