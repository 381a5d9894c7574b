"""Training transitions rebuilt from what a graph mission's agents saw: from its bag, or live (no rclpy).

A bag of the mission topics holds every input each agent saw: its camera images and poses (paired by
header stamp, as the agent node pairs them), the teammates' packets and the relay's round-end markers
on its `comms/in`, and the `goal_pose` it answered each step with. Replaying those inputs through the
agent's own core (`uav_ipp_agent.onboard.OnboardAgent`, with a decider that returns the recorded
action) rebuilds each agent's belief, action mask and actor planes step by step, exactly as on board.
The centralized part comes from all agents' images: they are fused into a global map the way the
sim's `World.measure` does (every UAV's footprint at its pose, in agent order, unquantized), which
gives the critic planes (`features.critic_planes`) and the team reward (paper Eq. 1) from its
weighted entropy before and after each step. No ground truth is needed, so a bag from real UAVs works
too. Policy probabilities are not on any topic: they are stored as unknown (NaN).

The inputs are gathered in a `MissionInputs` (one message at a time, from a bag's decoded messages or from
live subscriptions: the `trainer` node fills the same container from the topics), then
`transitions_from_inputs` replays them. The transitions go through `episode_dataset.EpisodeAssembler`, so
they obey the same rules and
format as collected ones. An agent whose inputs stop (failed, lost messages) ends the episode there,
flagged truncated. The mission YAML must be the one the graph flew (the launcher writes it into the
run folder as mission.yaml, next to bag/).
"""
from __future__ import annotations

import pathlib
from types import SimpleNamespace

import numpy as np

from uav_ipp_agent.belief import TOTAL_WEIGHTED_ENTROPY, BeliefStack
from uav_ipp_agent.features import critic_planes
from uav_ipp_agent.lattice import ACTION_DELTAS
from uav_ipp_agent.mission import MissionConfig, load_mission
from uav_ipp_agent.onboard import OnboardAgent, snap_to_lattice
from uav_ipp_agent.rejections import Rejected
from uav_ipp_agent.ros_messages import packet_from_msg, position_of, stamp_ns
from uav_ipp_sim.world import team_reward
from uav_ipp_train.data.bag_io import BagReader
from uav_ipp_train.data.episode_dataset import Episode, EpisodeAssembler

_TOPIC_KINDS = ('camera/image_raw', 'pose', 'goal_pose', 'comms/in')


class ReplayDecider:
    """A planner that answers with the actions a UAV actually took (step -> action)."""

    name = 'replay'

    def __init__(self, actions: dict[int, int], encoder_input_size: int | None = None):
        self.actions = actions
        self.encoder_input_size = encoder_input_size   # the replayed agent keeps an ADR encoder's inputs

    def act(self, view) -> int:
        return self.actions[view.step]


class MissionInputs:
    """What each agent of one graph mission saw: per UAV its images, poses and goal positions by header
    stamp (ns) and its comms/in messages, as `add` is given them (bag or live, same order per topic)."""

    def __init__(self, n_agents: int):
        self.n_agents = n_agents
        self.topics = [f'/uav{i}/{kind}' for i in range(n_agents) for kind in _TOPIC_KINDS]
        self.per_uav = {i: {'images': {}, 'poses': {}, 'goals': {}, 'packets': []} for i in range(n_agents)}

    def add(self, topic: str, msg) -> None:
        """Take one message of a /uavN/{camera/image_raw, pose, goal_pose, comms/in} topic (others ignored)."""
        parts = topic.split('/', 2)
        if len(parts) != 3 or not parts[1].startswith('uav') or not parts[1][3:].isdigit():
            return
        uav, kind = int(parts[1][3:]), parts[2]
        if uav >= self.n_agents or kind not in _TOPIC_KINDS:
            return
        box = self.per_uav[uav]
        if kind == 'camera/image_raw':
            box['images'].setdefault(stamp_ns(msg.header.stamp), msg)  # re-sends carry the same stamp
        elif kind == 'pose':
            box['poses'].setdefault(stamp_ns(msg.header.stamp), position_of(msg.pose))
        elif kind == 'goal_pose':
            box['goals'].setdefault(stamp_ns(msg.header.stamp), position_of(msg.pose))
        else:
            box['packets'].append(msg)


def _uav_inputs(reader: BagReader, n_agents: int) -> dict[int, dict]:
    """Per UAV: images, poses and goal positions by header stamp (ns), and its comms/in messages."""
    inputs = MissionInputs(n_agents)
    for message, msg in reader.decoded([t for t in inputs.topics if t in reader.topics]):
        inputs.add(message.topic, msg)
    return inputs.per_uav


def _action_between(agent: OnboardAgent, goal_position) -> int | None:
    """The action that moves the agent's node to the goal's lattice node (None: no single move)."""
    try:
        goal = snap_to_lattice(agent.lattice, goal_position, agent.config.area_size, agent.lattice_tolerance)
    except Rejected:
        return None
    hits = np.flatnonzero(np.all(ACTION_DELTAS == goal - agent.node, axis=1))
    return int(hits[0]) if hits.size else None


def transitions_from_graph_bag(bag, config: MissionConfig, episode_id: int = 0) -> list[SimpleNamespace]:
    """The Transition-shaped records (fields of uav_ipp_msgs/Transition) of one recorded mission."""
    return transitions_from_inputs(_bag_inputs(bag, config), config, episode_id)


def transitions_from_inputs(inputs: dict[int, dict], config: MissionConfig, episode_id: int = 0,
                            policy=None) -> list:
    """The Transition-shaped records of one mission from `MissionInputs.per_uav` (module doc). With an ADR
    `policy` (an ActorPolicy whose encoder reads map channels) each record also carries the features every
    agent's actor saw (`map_features`, (N, *F)), computed as the agent node computes them."""
    n, budget = config.n_agents, config.budget
    steps = {}   # uav -> sorted stamps that have both an image and a pose
    for uav, box in inputs.items():
        steps[uav] = sorted(set(box['images']) & set(box['poses']))
    n_steps = min([len(s) for s in steps.values()] + [budget + 1])
    size = policy.encoder_input_size if policy is not None and policy.uses_map_channels else None
    agents = [OnboardAgent(config, uav, ReplayDecider({}, size)) for uav in range(n)]
    global_map = BeliefStack(config, 1, pool_shape=agents[0].grid.shape)
    camera, lattice, grid = agents[0].camera, agents[0].lattice, agents[0].grid
    rows: list[dict] = []
    for t in range(n_steps):
        # 1. every UAV's step-t measurement and round, as on board
        images = []
        try:
            for uav, agent in enumerate(agents):
                box, stamp = inputs[uav], steps[uav][t]
                image_msg = box['images'][stamp]
                likelihood = agent.check_image(image_msg.height, image_msg.width, image_msg.encoding,
                                               image_msg.is_bigendian, image_msg.step, bytes(image_msg.data))
                agent.check_pose(box['poses'][stamp])
                agent.measure(box['poses'][stamp], likelihood)
                images.append(likelihood)
                for msg in box['packets']:
                    if int(msg.mission_step) == t:
                        try:
                            agent.receive(packet_from_msg(msg))
                        except Rejected:
                            pass  # rejected on board too (and counted there)
                agent.close_round(t)
        except Rejected:
            break  # an input the agent would refuse: the replay (and the episode) ends before step t
        # 2. the global map after step t's measurements (as World.measure fuses them) and the reward
        #    of the previous step's actions
        nodes = np.stack([agent.node for agent in agents])
        footprints = camera.footprints(lattice.position(nodes))
        global_map.apply_likelihood(np.zeros(n, dtype=np.int64), footprints, np.stack(images))
        weighted_entropy = float(global_map.totals[0, TOTAL_WEIGHTED_ENTROPY])
        if rows:
            before = rows[-1]['weighted_entropy']
            rows[-1]['reward'] = float(team_reward(config, before, weighted_entropy)[0])
        if t == budget:
            break
        # 3. the recorded decisions, replayed through each agent's own decide()
        recorded = [inputs[uav]['goals'].get(steps[uav][t]) for uav in range(n)]
        actions = [None if goal is None else _action_between(agent, goal) for agent, goal in zip(agents, recorded)]
        if any(a is None for a in actions):
            break  # a UAV did not (or could not) move on: the episode ends before this step
        decisions = []
        for agent, action in zip(agents, actions):
            agent.decider.actions[t] = action
            decisions.append(agent.decide())
        remaining = np.full((1, n), budget - t, dtype=np.int64)
        state = critic_planes(grid, nodes[None], remaining, budget, global_map.pooled_mean(0)[None],
                              np.stack([agent.own_bounds for agent in agents])[None])[0]
        features = None if size is None else \
            policy.encode_inputs(np.stack([agent.last_observation.encoder_inputs() for agent in agents]))
        rows.append({'planes': np.stack([agent.observations[-1] for agent in agents]), 'features': features,
                     'masks': np.stack([d.action_mask for d in decisions]),
                     'actions': np.asarray([d.action for d in decisions]), 'state': state,
                     'stamp': steps[0][t], 'weighted_entropy': weighted_entropy})
    rows = [r for r in rows if 'reward' in r]  # a last action whose outcome was not recorded has no reward
    records = []
    for t, row in enumerate(rows):
        stamp = row['stamp']
        records.append(SimpleNamespace(
            header=SimpleNamespace(stamp=SimpleNamespace(sec=stamp // 10**9, nanosec=stamp % 10**9)),
            episode_id=episode_id, step=t, n_agents=n, n_actions=len(ACTION_DELTAS),
            actions=row['actions'].astype(np.uint8), action_masks=row['masks'].astype(np.uint8).ravel(),
            policy_probs=[], actor_inputs=row['planes'].ravel(), actor_input_shape=list(row['planes'].shape[1:]),
            state=row['state'].ravel(), state_shape=list(row['state'].shape), reward=row['reward'],
            remaining_budget=np.full(n, budget - t - 1, dtype=np.uint16),
            terminated=t == budget - 1, truncated=t == len(rows) - 1 and t != budget - 1,
            map_features=row['features']))
    return records


def episodes_from_graph_bag(bag, mission=None, episode_id: int = 0) -> tuple[list[Episode], EpisodeAssembler]:
    """The mission of a graph bag as an episode (list of 0 or 1) and the assembler that checked it.

    mission: the mission YAML the graph flew; default: mission.yaml next to the bag folder, if any."""
    bag = pathlib.Path(bag)
    if mission is None and (bag.parent / 'mission.yaml').is_file():
        mission = bag.parent / 'mission.yaml'
    config = load_mission(mission)
    assembler = EpisodeAssembler(run=bag.parent.name or bag.name, source='graph_bag')
    with BagReader(bag) as reader:
        for message, msg in reader.decoded([t for t in reader.topics if t == '/mission/state']):
            assembler.mission_info.update(seed=int(msg.seed), scenario=str(msg.scenario))
    episodes = episodes_from_inputs(_bag_inputs(bag, config), config, assembler, episode_id)
    episodes += assembler.close('bag ended')
    return episodes, assembler


def _bag_inputs(bag, config: MissionConfig) -> dict[int, dict]:
    with BagReader(bag) as reader:
        return _uav_inputs(reader, config.n_agents)


def episodes_from_inputs(inputs: dict[int, dict], config: MissionConfig, assembler: EpisodeAssembler,
                         episode_id: int = 0, policy=None) -> list[Episode]:
    """The episodes `assembler` completes from one mission's inputs (the bag path and the live trainer); an
    ADR `policy` adds the encoder features its agents saw."""
    episodes = []
    for record in transitions_from_inputs(inputs, config, episode_id, policy):
        episodes += assembler.add(record)
    return episodes
