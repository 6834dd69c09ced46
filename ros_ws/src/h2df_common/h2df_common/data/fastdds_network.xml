<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The Fast DDS participant profile for a graph over two computers (docs/graph.md, an agent on a Raspberry Pi): the
  2 s lease of fastdds.xml (a dead process leaves the graph within 25 cycles), and the transports and discovery that
  ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET or ROS_STATIC_PEERS choose.

  And the writers' heartbeat of fastdds.xml, every 50 ms. A reliable reader acknowledges, and asks again for a lost
  datagram, only when its writer's heartbeat asks it, and it takes a writer's messages in order: with Fast DDS's
  3 s default, one datagram lost on the network holds back that writer's later messages to that reader for up to
  3 s (37 engine cycles of a remote agent's candidates), and a writer waiting for its acknowledgements (a source
  ending, a node stopping) waits 2 to 3 s for each message (measured on loopback: 56 ms with 50 ms).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="h2df_network" is_default_profile="true">
    <rtps>
      <builtin>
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
