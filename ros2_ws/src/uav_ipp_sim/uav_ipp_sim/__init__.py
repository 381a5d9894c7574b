"""uav_ipp_sim: the world. Everything here is what real hardware replaces.

- `terrain.py`          ground-truth scenarios and the scenario registry (SCENARIOS, PAPER_SCENARIOS)
- `sensor.py`           the noisy camera (truth-consistent with the agent's camera model)
- `comms_model.py`      radio range and link failures
- `world.py`            one mission stepped as the sim node runs it; seeds (`mission_rngs`, held-out seeds)
- `batched_world.py`    many missions stepped at once in process (training, evaluation, ADR collection),
                        with its kernels; read beside world.py: the same step
- `team_policies.py`    every UAV of a batched mission deciding as its agent node would
- `metrics.py`          mission quality against the truth (ROI entropy, F1, RMSE, coverage)
- `sim_node.py`, `comms_relay_node.py`   the ROS adapters

May import uav_ipp_agent and uav_ipp_msgs, never uav_ipp_train (tests/test_packages.py).
"""
