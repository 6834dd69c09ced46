<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The Fast DDS participant profile of every h2df process (env.sh exports FASTRTPS_DEFAULT_PROFILES_FILE=this file;
  ros2 launch and a second computer take it the same way). It changes one thing: how soon a process that died
  without saying goodbye (SIGKILL, a crash, a pulled cable) is dropped by the others.

  A participant announces itself every leaseAnnouncement and is dropped by the others once they heard nothing
  from it for leaseDuration (Fast DDS defaults: 3 s and 20 s). Until it is dropped, every writer that matched one
  of its readers keeps sending to it; over shared memory (the transport DDS uses between processes of one
  computer) that turns, one to four seconds after the death, into a rebuild of the dead reader's port on every
  write: 5 to 50 ms inside each publish of the plant, the bridge and the reference, until the lease runs out
  (docs/faults.md, measured with bench/bench_dead_reader.py). Dropped after 2 s, the dead process is gone before
  that begins. 0.5 s between announcements leaves four of them to a lease, for a process the machine keeps waiting.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="h2df_participant" is_default_profile="true">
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
