"""The rclpy-free cores of the graph's nodes: the sim's World, the agent's OnboardAgent, the radio patch
encoding, the launcher's mission preparation and graph. Fast: no processes, no DDS."""
import ast
import pathlib

import numpy as np
import pytest

from uav_ipp_agent.belief import quantize_increments
from uav_ipp_agent.camera import CameraModel, likelihood_to_logodds
from uav_ipp_agent.lattice import HOLD, Lattice
from uav_ipp_agent.mission import MissionConfig, MissionConfigError
from uav_ipp_agent.onboard import OnboardAgent, make_decider, snap_to_lattice
from uav_ipp_agent.packets import RELAY_SENDER_ID, CellPatch, TeamPacket, encode_patch, patch_update
from uav_ipp_agent.rejections import DUPLICATE_PACKETS, FUSED_PACKETS, REJECTED_PACKETS, REJECTED_POSES, Rejected
from uav_ipp_agent.ros_messages import packet_from_msg, packet_msg, time_msg
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.world import World
from uav_ipp_train.bringup.launcher import (
    GraphOptions,
    default_mission_file,
    mission_graph,
    node_command,
    prepare_mission,
)

REPO = pathlib.Path(__file__).resolve().parents[1]


def small_config(**changes):
    return MissionConfig(**{'n_agents': 3, 'budget': 4, 'seed': 2, **changes})


def test_world_steps_like_batched_missions():
    config = small_config()
    world, missions = World(config), BatchedMissions(config)
    missions.reset([config.seed])
    world.measure()
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(world.truth, missions.truth[0])
    for _ in range(config.budget):
        actions = rng.integers(0, 6, config.n_agents)
        executed = world.advance(actions)
        world.measure()
        result = missions.step(actions[None])
        np.testing.assert_array_equal(executed, result.executed_actions[0])
        np.testing.assert_array_equal(world.nodes, missions.nodes[0])
        assert world.reward_history[-1] == pytest.approx(float(result.rewards[0]), rel=1e-6)
    np.testing.assert_array_equal(world.global_map.logodds[0], missions.global_logodds(0))
    np.testing.assert_array_equal(world.seen, missions.seen[0])
    assert world.finished


def test_failed_uav_holds_its_node_and_takes_no_measurements():
    world = World(small_config())
    world.measure()
    world.fail(1)
    held = world.nodes[1].copy()
    executed = world.advance([0, 0, 0])
    assert executed[1] == HOLD and (world.nodes[1] == held).all()
    assert sorted(world.measure()) == [0, 2]
    assert world.remaining.tolist() == [3, 4, 3]
    assert world.action_to(0, world.lattice.position(world.nodes[0])) == HOLD
    east = world.nodes[0] + [1, 0, 0]
    if world.lattice.contains(east):
        assert world.action_to(0, world.lattice.position(east)) == 0


def agent_and_packets(config, saturate=False):
    """Agent 0 after its step-0 measurement, and step-0 packets of agents 1 and 2 over the same cells."""
    lattice, camera = Lattice.from_config(config), CameraModel(config)
    node = np.array([4, 4, 0])
    agent = OnboardAgent(config, 0, make_decider('lawnmower', config, 0))
    value = 0.9999 if saturate else 0.8
    agent.measure(lattice.position(node), np.full((57, 57), value, np.float32))
    packets = []
    for sender, v in ((1, value), (2, 1 - value)):
        teammate = node + [sender, 0, 0]
        fp = camera.footprints(lattice.position(teammate))
        codes, scale, _ = quantize_increments(likelihood_to_logodds(np.full((57, 57), v, np.float32), 9.21))
        packets.append(TeamPacket(sender, 0, 0, lattice.position(teammate), 4, (encode_patch(fp, codes, scale),)))
    return agent, packets


@pytest.mark.parametrize('saturate', [False, True])
def test_round_is_fused_in_sender_order_whatever_the_arrival_order(saturate):
    config = small_config()
    maps = []
    for order in ((0, 1), (1, 0)):
        agent, packets = agent_and_packets(config, saturate)
        for k in order:
            assert agent.receive(packets[k])
        assert agent.awaiting_round and not agent.round_closed
        agent.receive(TeamPacket(RELAY_SENDER_ID, 0, 0, np.zeros(3), 0))  # the relay's round-end marker
        decision = agent.decide()
        assert decision.heard == (1, 2) and agent.counts[FUSED_PACKETS] == 2
        maps.append(agent.belief.logodds.copy())
    np.testing.assert_array_equal(maps[0], maps[1])


def test_packet_rules():
    config = small_config()
    agent, packets = agent_and_packets(config)
    good = packets[0]
    assert agent.receive(good) and not agent.receive(good)                      # duplicate
    assert agent.counts[DUPLICATE_PACKETS] == 1
    bad = {
        'unknown sender': TeamPacket(7, 0, 0, good.position, 1, good.patches),
        'own id': TeamPacket(0, 99, 0, good.position, 1, good.patches),
        'too far ahead': TeamPacket(1, 5, 9, good.position, 1, good.patches),
        'too many patches': TeamPacket(1, 6, 1, good.position, 1, good.patches * 5),
        'oversized patch': TeamPacket(1, 7, 1, good.position, 1, (CellPatch(0, 0, np.zeros((300, 3), np.int8), 0.1),)),
        'leaves the map': TeamPacket(1, 8, 1, good.position, 1, (CellPatch(490, 0, np.zeros((5, 5), np.int8), 0.1),)),
        'bad scale': TeamPacket(1, 9, 1, good.position, 1, (CellPatch(0, 0, np.zeros((5, 5), np.int8), np.nan),)),
        'sender off the area': TeamPacket(1, 10, 1, np.array([80.0, 0.0, 5.0]), 1, good.patches),
    }
    for name, packet in bad.items():
        with pytest.raises(Rejected) as caught:
            agent.receive(packet)
        assert caught.value.counter == REJECTED_PACKETS, name
    assert agent.counts[REJECTED_PACKETS] == len(bad)
    agent.close_round(0)
    agent.decide()
    with pytest.raises(Rejected, match='stale'):
        agent.receive(TeamPacket(2, 50, 0, good.position, 1, good.patches))
    assert agent.receive(TeamPacket(2, 51, 1, good.position, 1, good.patches))  # next step: buffered


def test_images_and_poses_are_validated():
    config = small_config()
    agent = OnboardAgent(config, 0, make_decider('greedy', config, 0))
    good = np.full((57, 57), 0.7, '<f4')
    assert agent.check_image(57, 57, '32FC1', 0, 228, good.tobytes()).shape == (57, 57)
    assert agent.check_image(57, 57, '32FC1', 1, 228, good.astype('>f4').tobytes())[0, 0] == np.float32(0.7)
    for args in ((56, 57, '32FC1', 0, 228, good.tobytes()), (57, 57, 'mono8', 0, 57, bytes(57 * 57)),
                 (57, 57, '32FC1', 0, 228, good.tobytes()[:-4]),
                 (57, 57, '32FC1', 0, 228, np.full((57, 57), np.nan, '<f4').tobytes()),
                 (57, 57, '32FC1', 0, 228, np.full((57, 57), -0.1, '<f4').tobytes())):
        with pytest.raises(Rejected):
            agent.check_image(*args)
    assert agent.counts['rejected_images'] == 5
    np.testing.assert_array_equal(agent.check_pose([10.0, 45.0, 10.2]), [2, 9, 1])
    for position, frame in (([np.nan, 0, 5], 'map'), ([0, 0, 5], 'odom'), ([-3, 0, 5], 'map'), ([2.6, 0, 5], 'map')):
        with pytest.raises(Rejected) as caught:
            agent.check_pose(position, frame)
        assert caught.value.counter == REJECTED_POSES
    lattice = Lattice.from_config(config)
    np.testing.assert_array_equal(snap_to_lattice(lattice, [50.3, 0.0, 5.0], 50.0, 0.5), [10, 0, 0])
    with pytest.raises(Rejected, match='from the nearest lattice node'):
        snap_to_lattice(lattice, [10.0, 10.0, 30.0], 50.0, 0.5)


def test_radio_patch_survives_the_message_and_adds_the_env_increments():
    config = small_config()
    lattice, camera = Lattice.from_config(config), CameraModel(config)
    position = lattice.position(np.array([10, 2, 2]))        # clipped at the east edge: not square
    fp = camera.footprints(position)
    likelihood = np.where(np.random.default_rng(1).random((57, 57)) < 0.3, 0.625, 0.375).astype(np.float32)
    increments = likelihood_to_logodds(likelihood, 9.21)
    codes, scale, dequantized = quantize_increments(increments)
    packet = TeamPacket(2, 17, 3, position, 5, (encode_patch(fp, codes, scale),))
    back = packet_from_msg(packet_msg(packet, time_msg(3_000_000_000)))
    assert (back.sender, back.sequence, back.step, back.remaining) == (2, 17, 3, 5)
    np.testing.assert_array_equal(back.position, position)
    patch = back.patches[0]
    assert patch.codes.shape == (int(fp.n_rows[0]), int(fp.n_cols[0])) and patch.codes.shape[0] != patch.codes.shape[1]
    footprints, cell_increments = patch_update(patch)
    rows, cols = fp.pixel_rows[0, :fp.n_rows[0]], fp.pixel_cols[0, :fp.n_cols[0]]
    np.testing.assert_array_equal(cell_increments, dequantized[np.ix_(rows, cols)])
    assert footprints.bounds.tolist() == fp.bounds.tolist()


def test_prepare_mission_applies_overrides_and_names_bad_keys():
    config, parameters = prepare_mission(default_mission_file(), ['budget=3', 'scenario.name=corner', 'seed=9'])
    assert (config.budget, config.scenario.name, config.seed) == (3, 'corner', 9)
    assert parameters['/**']['ros__parameters']['mission']['budget'] == 3
    for bad, message in (('budgett=3', 'budgett'), ('budget=-1', 'budget'), ('scenario.nme=x', 'scenario.nme'),
                         ('budget', 'KEY=VALUE')):
        with pytest.raises(MissionConfigError, match=message):
            prepare_mission(default_mission_file(), [bad])


def test_graph_has_one_agent_per_uav_with_its_namespace():
    config = small_config(n_agents=4)
    specs = mission_graph(config, GraphOptions(planner='random', output_dir='/tmp/run'))
    assert [s.label for s in specs] == ['sim', 'comms_relay', 'uav0', 'uav1', 'uav2', 'uav3']
    command = node_command(specs[3], '/tmp/run/mission.yaml')
    assert command[1:] == ['--ros-args', '--enclave', '/uav_ipp/uav1', '-r', '__node:=agent', '-r', '__ns:=/uav1',
                           '--params-file',
                           '/tmp/run/mission.yaml', '-p', 'uav_id:=1', '-p', 'planner:=random', '-p',
                           'comms_wait_timeout:=3.0', '-p', 'mode:=lockstep', '-p', 'sim_timeout:=10.0', '-p',
                           'output_dir:=/tmp/run/agents']
    keyed = mission_graph(config, GraphOptions(team_key_file='/run/team.key'))
    assert all(spec.parameters['team_key_file'] == '/run/team.key' for spec in keyed)
    assert not any('team_key_file' in spec.parameters for spec in specs)
    drivers = mission_graph(config, GraphOptions(planner='random', mode='drivers', real_time_factor=3.0))
    sim, relay, agent = drivers[0].parameters, drivers[1].parameters, drivers[3].parameters
    assert sim['mode'] == relay['mode'] == agent['mode'] == 'drivers' and sim['real_time_factor'] == 3.0
    assert agent['use_sim_time'] is relay['use_sim_time'] is True and 'use_sim_time' not in sim
    with pytest.raises(MissionConfigError, match='mode'):
        mission_graph(config, GraphOptions(mode='teleport'))


def test_launch_file_builds_the_launcher_graph():
    """launch is not installed here, so the launch file itself runs only on a full ROS install. Its node list
    comes from the same functions as the `mission` launcher's: with default arguments both give the same
    processes, parameters and command lines, and the defaults agree (the agent's own default planner, coma)."""
    from uav_ipp_train.bringup import mission_cli
    from uav_ipp_train.bringup.launcher import LAUNCH_ARGUMENTS, graph_options_from_arguments, launch_argument_defaults
    path = REPO / 'ros2_ws/src/uav_ipp_train/launch/mission.launch.py'
    tree = ast.parse(path.read_text())
    names = {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}
    functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    assert {'mission_graph', 'graph_options_from_arguments', 'launch_argument_defaults', 'OnProcessExit',
            'Shutdown', 'Node'} <= names
    config = small_config(n_agents=3)
    cli_args = mission_cli.build_parser().parse_args([])
    from_cli = mission_cli.graph_options(cli_args, '/tmp/run')
    from_launch = graph_options_from_arguments({**launch_argument_defaults(), 'output_dir': '/tmp/run'})
    assert from_cli == from_launch and from_cli.planner == 'coma'
    cli_specs, launch_specs = mission_graph(config, from_cli), mission_graph(config, from_launch)
    assert cli_specs == launch_specs
    assert [node_command(s, 'm.yaml') for s in cli_specs] == [node_command(s, 'm.yaml') for s in launch_specs]
    drivers = {**launch_argument_defaults(), 'mode': 'drivers', 'real_time_factor': '2.5'}
    assert mission_graph(config, graph_options_from_arguments(drivers)) == \
        mission_graph(config, mission_cli.graph_options(
            mission_cli.build_parser().parse_args(['--mode', 'drivers', '--real-time-factor', '2.5']), ''))
    assert set(launch_argument_defaults()) == set(LAUNCH_ARGUMENTS)
    with pytest.raises(MissionConfigError, match='latency'):
        graph_options_from_arguments({'latency': 'soon'})


def test_agent_node_never_touches_ground_truth():
    source = (REPO / 'ros2_ws/src/uav_ipp_agent/uav_ipp_agent/agent_node.py').read_text()
    assert 'ground_truth' not in source


def test_launcher_refuses_timeouts_that_would_fail_healthy_agents(capsys):
    from uav_ipp_train.bringup.mission_cli import main
    assert main(['--goal-timeout', '1.0', '--comms-wait-timeout', '3.0']) == 2
    assert 'timeouts must satisfy' in capsys.readouterr().err


def test_ros_domain_leases_are_exclusive_across_processes():
    import subprocess
    import sys
    import time

    from uav_ipp_train.bringup.launcher import lease_ros_domain
    with lease_ros_domain(37) as first:
        holder = subprocess.Popen([sys.executable, '-c', 'import sys, time\n'
                                   'from uav_ipp_train.bringup.launcher import lease_ros_domain\n'
                                   f'with lease_ros_domain({first}) as d:\n'
                                   '    print(d, flush=True); time.sleep(30)'], stdout=subprocess.PIPE, text=True)
        try:
            other = int(holder.stdout.readline())
            assert other != first
            with lease_ros_domain(other) as mine:
                assert mine not in (first, other)
        finally:
            holder.kill()
            holder.wait()
    time.sleep(0.1)
    with lease_ros_domain(other) as again:  # released when its holder died
        assert again == other


def test_a_stamp_flood_never_evicts_the_steps_own_image_or_pose():
    """The lock-step agent buffers unpaired images and poses by stamp (8 each); a flood of other stamps, future
    or between steps, is dropped before the entry stamped for the step the sim announced."""
    from uav_ipp_agent.agent_node import AgentNode
    step = 5_000_000_000
    buffer = {step: 'the step'}
    buffer.update({step + 10_000_000 * k: 'future flood' for k in range(1, 40)})
    buffer.update({step - 1_000_000 * k: 'stale flood' for k in range(1, 40)})
    AgentNode._trim(buffer, step)
    assert len(buffer) == 8 and buffer[step] == 'the step'
    newest = {k: k for k in range(20)}
    AgentNode._trim(newest, None)             # no sim seen (hardware): the newest entries stay
    assert sorted(newest) == list(range(12, 20))


def test_every_run_gets_a_fresh_team_key_unless_told_otherwise(tmp_path):
    from uav_ipp_agent.team_auth import key_file_is_private, load_key
    from uav_ipp_train.bringup.launcher import NO_TEAM_KEY, team_key
    first, second = team_key('', str(tmp_path / 'a')), team_key('', str(tmp_path / 'b'))
    assert key_file_is_private(first) and load_key(first) != load_key(second)
    assert team_key(NO_TEAM_KEY, str(tmp_path)) == ''                 # the explicit unauthenticated graph
    assert team_key(first, str(tmp_path / 'c')) == first and not (tmp_path / 'c').exists()
    (tmp_path / 'short.key').write_text('abcd')
    with pytest.raises(MissionConfigError, match='at least'):
        team_key(str(tmp_path / 'short.key'), str(tmp_path))
