<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The stack's Fast DDS participant profile (aqm_common.rosenv sets FASTRTPS_DEFAULT_PROFILES_FILE
  to this file unless it is set already).  Only the participant's initial announcements change:
  40 every 0.1 s (4 s) instead of Fast DDS's 5 (0.5 s).  A participant that starts after another
  one's initial announcements has ended learns of it only at its next lease announcement, every
  3 s: `aqm run`'s recorder then matched the loop's publishers 2 to 3 s after the tuner's push
  (docs/performance.md, "aqm run: command to first sample").  QoS stays the code's
  (RMW_FASTRTPS_USE_QOS_FROM_XML is not set).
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
