<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The Fast DDS participant profile of every h2df process on one computer (h2df_common.dds; env.sh and the tests set
  it with ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT, so that ROS takes DDS's settings from here). Two choices,
  both about a process that dies without saying goodbye (SIGKILL, a crash); docs/faults.md has the measurements.

  UDP on 127.0.0.1 only, no shared memory. Over Fast DDS's shared-memory transport (which ROS's LOCALHOST range
  always adds) processes share locks and ports: a process killed while it held its port's lock left every writer
  to it blocked for 1 s (the lock's timeout), and writers kept rebuilding a dead reader's port inside each publish.
  Over UDP a dead reader's socket is only gone. Every locator is 127.0.0.1 and discovery is unicast to the initial
  peer 127.0.0.1 (participants 0 to 63 of the domain): no packet leaves the computer, as with LOCALHOST.

  A lease of 2 s: a participant announces itself every 0.5 s and is dropped by the others after 2 s of silence
  (Fast DDS's defaults: 3 s and 20 s), so a dead process leaves the graph, its endpoints with it, within 25 cycles.

  What UDP asks for in return: a socket's queue can overflow while its process waits for a core (the recorder
  takes every topic), and a reliable writer repairs a lost datagram only from what its history (50 messages, a
  third of a second of lockstep cycles) still holds, when a reader answers its heartbeat. So the sockets get 4 MB
  queues (as far as net.core.rmem_max and wmem_max allow; Fast DDS's default is the system's 208 KB) and the
  writers a heartbeat every 50 ms (Fast DDS's default: 3 s, long after a lockstep writer's history moved on).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>h2df_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      <maxInitialPeersRange>64</maxInitialPeersRange>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="h2df_loopback" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>h2df_udp_loopback</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <defaultUnicastLocatorList>
        <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
      </defaultUnicastLocatorList>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
        <discovery_config>
          <leaseDuration><sec>2</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="h2df_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
