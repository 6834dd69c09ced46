<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The Fast DDS participant profile for a graph over two computers (docs/graph.md, an agent on a Raspberry Pi): the
  2 s lease of fastdds.xml (a dead process leaves the graph within 25 cycles), and the transports and discovery that
  ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET or ROS_STATIC_PEERS choose.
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
</profiles>
