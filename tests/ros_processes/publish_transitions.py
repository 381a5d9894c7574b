"""Publish Transition messages of real in-process missions, as the sim node would (test helper process).

Usage: publish_transitions.py EXPECTED_NPZ SUBSCRIBERS [WAIT_S]

Publishing starts once SUBSCRIBERS readers of /train/transitions are matched (or WAIT_S passed).

Episodes 0 and 1 are complete 5-step lawnmower missions (seeds 10, 11); episode 0 also carries bad
transitions (NaN state, wrong action count, masked action) and one duplicate step, which a collector
must reject / drop. Episode 2 stops after 2 steps (left open). The arrays the collector should store
for episodes 0 and 1 are written to EXPECTED_NPZ. Prints 'published' and stays up until killed.
"""
import sys
import time

import numpy as np
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from uav_ipp_msgs.msg import MissionState, Transition

from uav_ipp_agent.features import ACTOR_PLANES
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.team_policies import make_team_policy

P = len(ACTOR_PLANES)  # actor planes per UAV

BUDGET = 5


def transition(episode_id, step, actions, masks, probs, planes, state, reward, budget, terminated) -> Transition:
    msg = Transition(episode_id=episode_id, step=step, n_agents=actions.shape[0], n_actions=masks.shape[1],
                     reward=float(reward), terminated=bool(terminated), truncated=False)
    msg.header.frame_id = 'map'
    msg.header.stamp.sec = 100 * episode_id + step
    msg.actions = actions.astype(np.uint8).tolist()
    msg.action_masks = masks.astype(np.uint8).ravel().tolist()
    msg.policy_probs = probs.astype(np.float32).ravel().tolist()
    msg.actor_inputs = planes.astype(np.float32).ravel().tolist()
    msg.actor_input_shape = list(planes.shape[1:])
    msg.state = state.astype(np.float32).ravel().tolist()
    msg.state_shape = list(state.shape)
    msg.remaining_budget = budget.astype(np.uint16).tolist()
    return msg


def mission_transitions(config, episode_id, seed, n_steps):
    """(Transition messages, expected arrays) of one mission flown by the lawnmower team."""
    missions = BatchedMissions(config, 1)
    policy = make_team_policy('lawnmower', config)
    missions.reset([seed])
    policy.reset(missions, np.arange(1))
    msgs, rows = [], []
    for step in range(n_steps):
        masks, planes, state = missions.action_masks()[0], missions.actor_observations()[0], missions.critic_state()[0]
        actions = policy(missions)[0]
        probs = np.eye(masks.shape[1], dtype=np.float32)[actions]  # deterministic planner: one-hot
        result = missions.step(actions[None])
        msgs.append(transition(episode_id, step, actions, masks, probs, planes, state, result.rewards[0],
                               missions.remaining[0], result.terminated[0]))
        rows.append({'actions': actions, 'action_masks': masks, 'policy_probs': probs, 'actor_inputs': planes,
                     'state': state, 'rewards': result.rewards[0], 'terminated': result.terminated[0]})
    return msgs, {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def main() -> int:
    expected_path, subscribers = sys.argv[1], int(sys.argv[2])
    wait = float(sys.argv[3]) if len(sys.argv) > 3 else 30.0
    config = MissionConfig().replace(budget=BUDGET)
    episodes = [mission_transitions(config, e, 10 + e, BUDGET if e < 2 else 2) for e in range(3)]
    np.savez(expected_path, **{f'ep{e}_{name}': values for e, (_, arrays) in enumerate(episodes[:2])
                               for name, values in arrays.items()})

    good = episodes[0][0]
    nan_state = transition(0, 1, np.zeros(4), np.ones((4, 6)), np.full((4, 6), 1 / 6), np.zeros((4, P, 11, 11)),
                           np.full((5, 11, 11), np.nan), 0.5, np.zeros(4), False)
    wrong_count = transition(0, 2, np.zeros(3), np.ones((4, 6)), np.full((4, 6), 1 / 6),
                             np.zeros((4, P, 11, 11)), np.zeros((5, 11, 11)), 0.5, np.zeros(4), False)
    wrong_count.n_agents = 4  # 3 actions for 4 agents
    masked = transition(0, 2, np.zeros(4), np.zeros((4, 6)), np.full((4, 6), 1 / 6), np.zeros((4, P, 11, 11)),
                        np.zeros((5, 11, 11)), 0.5, np.zeros(4), False)
    sequence = [good[0], nan_state, good[1], good[1], wrong_count, masked, *good[2:], *episodes[1][0], *episodes[2][0]]

    rclpy.init()
    node = rclpy.create_node('transition_publisher')
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    publisher = node.create_publisher(Transition, '/train/transitions', qos)
    state_publisher = node.create_publisher(
        MissionState, '/mission/state',
        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    state_publisher.publish(MissionState(phase=MissionState.PHASE_RUNNING, n_agents=4, seed=10, scenario='strip'))
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline and publisher.get_subscription_count() < subscribers:
        time.sleep(0.05)
    time.sleep(0.3)
    for msg in sequence:
        publisher.publish(msg)
        time.sleep(0.02)
    print('published', len(sequence), flush=True)
    try:
        while rclpy.ok():  # rclpy's signal handler shuts the context down on SIGINT / SIGTERM
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
