<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The Fast DDS participant profile of `aqm run`'s own process (aqm_bringup.orchestrate.Session
  sets FASTRTPS_DEFAULT_PROFILES_FILE to this file unless it is set; the node processes do not
  get it).  Only the initial announcements change: 40 every 0.1 s (4 s) instead of Fast DDS's
  5 (0.5 s).  That participant starts before the nodes' participants, and a participant that
  starts after another one's initial announcements have ended learns of that one only at its
  next lease announcement, every 3 s: `aqm run`'s recorder then matched the loop's publishers
  2 to 3 s after the tuner's push (docs/performance.md, "aqm run: command to first sample").
  QoS stays the code's (RMW_FASTRTPS_USE_QOS_FROM_XML is not set).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="aqm_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <initialAnnouncements>
              <count>40</count>
              <period><nanosec>100000000</nanosec></period>
            </initialAnnouncements>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
