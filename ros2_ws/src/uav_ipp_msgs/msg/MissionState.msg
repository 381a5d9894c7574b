# The mission as the simulator (or a mission supervisor on hardware) sees it; reliable + transient-local.

uint8 PHASE_WAITING = 0      # waiting for agents to come up
uint8 PHASE_RUNNING = 1
uint8 PHASE_FINISHED = 2     # every live agent spent its budget
uint8 PHASE_ABORTED = 3

# stamp: time of the step start (sim time); frame_id: "map".
std_msgs/Header header
uint8 phase
# Step index: number of lattice moves completed; measurements of step t are published with it.
uint32 step
# Team size at mission start.
uint16 n_agents
# UAV indices still flying, and those marked failed (missed the goal timeout, process died).
uint16[] live_agents
uint16[] failed_agents
# Remaining action budget per UAV index (length n_agents).
uint16[] remaining_budget
# Mission seed and scenario name, so a recording identifies its mission.
uint64 seed
string scenario
# Lock-step sim only: per UAV index (n_agents x 32 bytes), the first 16 bytes of the SHA-256 of the step's
# image data, then of its pose (x, y, z as float64 little-endian) (uav_ipp_agent.team_auth.frame_digest).
# Signed with the state, it lets an agent tell the sim's frames from an outside publisher's. Empty: no
# attestation (drivers mode, real drivers).
uint8[] frame_digests
# HMAC-SHA256 of the message under the team key (uav_ipp_agent.team_auth); empty when unsigned.
uint8[] auth_tag
