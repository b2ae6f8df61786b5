<?xml version="1.0"?>
<mavlink>
  <!-- swarmguard dialect: common.xml plus the swarm's peer-sensing reports.   -->
  <!-- Message id range used: 54000 - 54009 (free in every dialect pymavlink   -->
  <!-- 2.4.50 ships).                                                          -->
  <include>common.xml</include>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="SWARM_ENTITY_KIND">
      <description>What the entities of a SWARM_PEER_REPORT are.</description>
      <entry value="0" name="SWARM_ENTITY_VEHICLE">
        <description>Other vehicles of the swarm; ids are their MAVLink system ids.</description>
      </entry>
      <entry value="1" name="SWARM_ENTITY_LANDMARK">
        <description>Landmarks/targets of the mission; ids are 0-based landmark indices.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="54000" name="SWARM_PEER_REPORT">
      <description>What the sending vehicle perceives of up to 16 entities (neighbour vehicles or landmarks): their positions relative to the sender, in metres, local NED axes (north, east, down), offset = entity - sender. A vehicle with more entities in view sends several messages per report cycle (same time_boot_ms, increasing chunk). Byzantine vehicles may send false values; nothing in the message says so.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Sender's time since boot when the entities were sensed.</field>
      <field type="uint8_t" name="entity_kind" enum="SWARM_ENTITY_KIND">Kind of every entity in this message.</field>
      <field type="uint8_t" name="chunk">Index of this message within the report cycle, 0-based.</field>
      <field type="uint8_t" name="n_chunks">Number of messages in this report cycle for this entity kind.</field>
      <field type="uint8_t" name="count">Number of valid entries in the arrays (0..16); entries past count are zero.</field>
      <field type="uint16_t[16]" name="ids">Entity ids: sysid for vehicles, landmark index for landmarks.</field>
      <field type="float[16]" name="north_m" units="m">North offset of each entity from the sender.</field>
      <field type="float[16]" name="east_m" units="m">East offset of each entity from the sender.</field>
      <field type="float[16]" name="down_m" units="m">Down offset of each entity from the sender.</field>
    </message>
  </messages>
</mavlink>
