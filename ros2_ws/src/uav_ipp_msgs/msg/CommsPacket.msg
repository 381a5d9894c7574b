# What one UAV sends its teammates each step (topic comms/out, forwarded to comms/in of UAVs in range).
# Receivers deduplicate by (sender_id, sequence): a re-delivery counts once; a second, different packet
# under the same key is an alarm and neither is fused (uav_ipp_agent.onboard). With a team key every
# packet carries its sender's tag (auth_tag) and receivers and the relay drop any other.

# stamp: time the packet was created (sim time under /clock); frame_id: "map".
std_msgs/Header header
# UAV index of the sender (0-based, same N as the /uavN namespace).
uint16 sender_id
# Per-sender sequence number, strictly increasing by one per packet sent, starting at 0.
uint32 sequence
# Mission step (lattice moves completed) at which the carried measurement was taken.
uint32 mission_step
# Sender's pose in frame `map` (ENU, m): position of the camera centre; orientation unused (identity).
geometry_msgs/Pose sender_pose
# Actions the sender may still take (mission budget minus actions taken).
uint16 remaining_budget
# The sender's own measurements since its previous packet (normally exactly one footprint).
MeasurementPatch[] patches
# HMAC-SHA256 of the message under the team key (uav_ipp_agent.team_auth); empty when unsigned.
uint8[] auth_tag
