<?xml version="1.0" encoding="UTF-8"?>
<!-- vfd-hal: DDS on this host only (loopback), no multicast. For ROS 2 nodes on the same
     host: export CYCLONEDDS_URI=file://$PWD/ros2/cyclonedds.xml
     RMW_IMPLEMENTATION=rmw_cyclonedds_cpp -->
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface address="127.0.0.1" multicast="false"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
    </General>
    <Discovery>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>
      <Peers>
        <Peer address="127.0.0.1"/>
      </Peers>
    </Discovery>
  </Domain>
</CycloneDDS>
