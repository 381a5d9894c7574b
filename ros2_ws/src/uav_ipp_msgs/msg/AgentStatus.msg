# Health and progress of one agent node (topic status, reliable).

uint8 STATE_STARTING = 0
uint8 STATE_WAITING = 1      # ready, waiting for the next mission step
uint8 STATE_PLANNING = 2     # measurement received, deciding the next waypoint
uint8 STATE_FLYING = 3       # goal_pose sent, waiting for the move to complete
uint8 STATE_DONE = 4         # budget spent
uint8 STATE_FAILED = 5       # refused to continue (see message)

# stamp: time of this status; frame_id: "map".
std_msgs/Header header
# UAV index (0-based).
uint16 uav_id
uint8 state
# Mission step the agent last acted on.
uint32 mission_step
# Actions the agent may still take.
uint16 remaining_budget
# Planner in use: "coma", "greedy", "lawnmower" or "random".
string planner
uint8 ACTION_HOLD = 254      # last_action of a boxed-in UAV: no move allowed, its goal is its own node
# Last action index sent (0 E, 1 S, 2 W, 3 N, 4 up, 5 down; ACTION_HOLD; 255 = none yet). The lock-step sim
# flies a goal only when this (signed) names it.
uint8 last_action
# Mean binary entropy of the agent's own belief map (nats per cell, 0 .. ln 2).
float32 map_entropy
# Inputs rejected since start, by cause (counted, logged, never fatal).
uint32 rejected_images
uint32 rejected_poses
uint32 rejected_packets
# Teammate packets fused, and duplicates ignored, since start.
uint32 fused_packets
uint32 duplicate_packets
# Second, different packets under a (sender, sequence) already taken: an impostor or a duplicate agent
# (alarm; never fused, never first-wins).
uint32 conflicting_packets
# Messages dropped for a missing or wrong team tag (CommsPacket, MissionState), and second publishers
# seen on topics that must have one (uav_ipp_agent.graph_watch).
uint32 unauthenticated_messages
uint32 publisher_alarms
# Human-readable detail (reason for FAILED, last rejection).
string message
# HMAC-SHA256 of the message under the team key (uav_ipp_agent.team_auth); empty when unsigned.
uint8[] auth_tag
