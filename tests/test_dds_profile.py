"""The DDS every h2df process talks on one computer (h2df_common.dds): the Fast DDS profile keeps every locator on
127.0.0.1, over UDP only, with the 2 s participant lease; another middleware gets ROS's LOCALHOST range."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ElementTree

import pytest
from h2df_common.dds import FAST_DDS, NETWORK_PROFILE, PROFILE, WRITER_HEARTBEAT_S, loopback_environment

NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def profile(path):
    return ElementTree.parse(path).getroot()


def test_every_locator_and_interface_of_the_profile_is_loopback():
    root = profile(PROFILE)
    (participant,) = root.findall("p:participant", NS)
    assert participant.get("is_default_profile") == "true"
    assert participant.find("p:rtps/p:useBuiltinTransports", NS).text == "false"   # no shared memory, no default UDP
    (transport,) = root.findall("p:transport_descriptors/p:transport_descriptor", NS)
    assert transport.find("p:type", NS).text == "UDPv4"
    assert [a.text for a in transport.findall("p:interfaceWhiteList/p:address", NS)] == ["127.0.0.1"]
    assert participant.find("p:rtps/p:userTransports/p:transport_id", NS).text == transport.find(
        "p:transport_id", NS).text
    addresses = [a.text for a in participant.iter(f"{{{NS['p']}}}address")]
    assert addresses and set(addresses) == {"127.0.0.1"}   # default, metatraffic and initial peers
    assert not participant.findall(".//p:metatrafficMulticastLocatorList/p:locator", NS)


@pytest.mark.parametrize("path", [PROFILE, NETWORK_PROFILE])
def test_both_profiles_drop_a_silent_participant_after_2_s(path):
    config = profile(path).find("p:participant/p:rtps/p:builtin/p:discovery_config", NS)
    assert int(config.find("p:leaseDuration/p:sec", NS).text) == 2
    announcement = config.find("p:leaseAnnouncement", NS)
    assert int(announcement.find("p:sec", NS).text) + int(announcement.find("p:nanosec", NS).text) / 1e9 == 0.5


@pytest.mark.parametrize("path", [PROFILE, NETWORK_PROFILE])
def test_a_writer_asks_its_readers_as_often_as_a_finishing_source_counts_on(path):
    # h2df_common.graph.finish stays two heartbeats after it took its last message, for its readers to acknowledge it
    (writer,) = profile(path).findall("p:data_writer", NS)
    assert writer.get("is_default_profile") == "true"
    period = writer.find("p:times/p:heartbeatPeriod", NS)
    assert int(period.find("p:sec", NS).text) + int(period.find("p:nanosec", NS).text) / 1e9 == WRITER_HEARTBEAT_S


def test_fast_dds_takes_the_profile_as_it_is_and_another_middleware_gets_localhost():
    assert loopback_environment(FAST_DDS) == {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT",
                                              "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE)}
    assert loopback_environment("rmw_cyclonedds_cpp") == {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


def test_the_command_prints_what_env_sh_evaluates():
    printed = subprocess.run([sys.executable, "-m", "h2df_common.dds"], capture_output=True, text=True, check=True,
                             env={**os.environ, "RMW_IMPLEMENTATION": FAST_DDS}).stdout.splitlines()
    assert printed == [f"export {name}={value}" for name, value in loopback_environment(FAST_DDS).items()]
