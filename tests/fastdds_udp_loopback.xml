<?xml version="1.0" encoding="UTF-8" ?>
<!-- The tests' Fast DDS transport: UDPv4 on the loopback interface only, no shared memory.

     The suite kills nodes with SIGKILL on purpose (a controller killed mid-run, a launch that overruns).
     A killed participant leaves its shared-memory port in /dev/shm, and a later participant that opens
     the same port can stay deaf to it: a launch's configure request never reached its controller, and a
     simulator hung in its teardown past SIGTERM (CI of beb0458; Fast-DDS issues #1144 and #5053,
     rmw_fastrtps #531). UDP on 127.0.0.1 keeps the tests' DDS real and local without that state.
     conftest.py loads this with ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET: LOCALHOST makes rmw_fastrtps add
     shared memory back; the whitelist below keeps discovery on the loopback all the same.
     SLIP_TEST_DDS=default runs the suite on Fast DDS's own transports instead. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="slip_tests_udp_loopback" is_default_profile="true">
      <rtps>
        <userTransports><transport_id>udp_loopback</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
