"""Bags: `record` writes rosbag2 mcap that rosbags and the mcap library both read (custom types decoded with
the stored definitions), survives SIGINT / SIGTERM / SIGKILL, `play` keeps timing and QoS; `analyze` without
radio patches and on bad input. Real processes over DDS on loopback. (`analyze` on a bag of the real graph:
tests/test_collector.py.)"""
import json
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from ament_index_python.packages import get_package_prefix, get_package_share_directory
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from uav_ipp_sim.metrics import mission_metrics
from uav_ipp_train.data.analyze_cli import main as analyze_main
from uav_ipp_train.data.bag_io import BagReader, BagWriter, make_qos

HELPERS = pathlib.Path(__file__).parent / 'ros_processes'
sys.path.insert(0, str(HELPERS))
from process_control import stop  # noqa: E402
from publish_mission_topics import round_messages  # noqa: E402

pytestmark = pytest.mark.ros
BIN = pathlib.Path(get_package_prefix('uav_ipp_train')) / 'lib' / 'uav_ipp_train'
ROUNDS, PERIOD = 5, 0.2
ROUND_TOPICS = sorted(round_messages(0))
ALL_TOPICS = sorted(ROUND_TOPICS + ['/ground_truth/map'])


def start(command, env, log: pathlib.Path):
    return subprocess.Popen([str(c) for c in command], env=env, stdout=log.open('w'), stderr=subprocess.STDOUT)


def kill_all(*processes):
    for process in processes:
        if process is not None and process.poll() is None:
            process.kill()
            process.wait()


def wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f'timed out waiting for {what}')


def record_sample(tmp_path, env, name, stop_signal=signal.SIGINT, flush_period=1.0):
    """Publisher process + recorder process; returns (bag path, recorder return code, recorder log)."""
    bag, log = tmp_path / name, tmp_path / f'{name}.log'
    publisher = start([sys.executable, HELPERS / 'publish_mission_topics.py', ROUNDS, PERIOD, 30], env,
                      tmp_path / f'{name}_publisher.log')
    recorder = None
    try:
        time.sleep(1.0)  # /ground_truth/map is published before the recorder exists: it must arrive latched
        recorder = start([BIN / 'record', '-o', bag, '--flush-period', flush_period], env, log)
        assert publisher.wait(timeout=60) == 0, (tmp_path / f'{name}_publisher.log').read_text()
        if stop_signal == signal.SIGKILL:
            time.sleep(flush_period + 0.5)  # let one flush pass after the last message
        rc = stop(recorder, stop_signal)
    finally:
        kill_all(publisher, recorder)
    return bag, rc, log.read_text()


def check_contents(decoded: dict):
    """decoded[topic] = list of messages (rosbags or mcap_ros2 objects, same field names)."""
    assert len(decoded['/ground_truth/map']) == 1
    truth = np.asarray(decoded['/ground_truth/map'][0].data).reshape(12, 12)
    assert (truth[:, :6] == 100).all() and (truth[:, 6:] == 0).all()
    for topic in ROUND_TOPICS:
        assert 1 <= len(decoded[topic]) <= ROUNDS, topic
    for topic in ('/uav0/comms/out', '/uav0/map', '/uav0/pose', '/mission/state'):  # reliable: all of them
        assert len(decoded[topic]) == ROUNDS, topic
    for i in range(ROUNDS):
        expected = round_messages(i)
        packet = decoded['/uav0/comms/out'][i]
        assert (packet.sequence, packet.mission_step, packet.remaining_budget) == (i, i, 10 - i)
        assert list(packet.patches[0].data) == [i, -i, 127, -127] and packet.patches[0].scale == 0.25
        assert list(decoded['/uav0/map'][i].data) == list(expected['/uav0/map'].data)
        assert decoded['/uav0/pose'][i].pose.position.x == 5.0 * i
        state = decoded['/mission/state'][i]
        assert (state.step, state.seed, state.scenario, list(state.remaining_budget)) == (i, 7, 'strip', [10 - i])
    image = decoded['/uav0/camera/image_raw'][-1]
    assert image.encoding == '32FC1' and image.width == 4


def read_with_rosbags(bag):
    typestore = get_typestore(Stores.EMPTY)
    decoded = {}
    with Reader(bag) as reader:
        for conn in reader.connections:  # the bag's own definitions, nothing installed
            typestore.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        for conn, _, data in reader.messages():
            decoded.setdefault(conn.topic, []).append(typestore.deserialize_cdr(data, conn.msgtype))
    return decoded


def read_with_mcap(mcap_file, seeking=True):
    decoded, schemas = {}, {}
    with open(mcap_file, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()]) if seeking else \
            NonSeekingReader(stream, decoder_factories=[DecoderFactory()])
        try:
            # file order: log-time order would sort (read everything) before yielding the first message
            for schema, channel, _, msg in reader.iter_decoded_messages(log_time_order=seeking):
                schemas[channel.topic] = schema
                decoded.setdefault(channel.topic, []).append(msg)
        except EndOfFile:
            assert not seeking, 'a finalized bag must read to its end'
    return decoded, schemas


def installed_type_hash(msgtype):
    package, _, name = msgtype.split('/')
    description = json.loads((pathlib.Path(get_package_share_directory(package)) / 'msg' / f'{name}.json').read_text())
    return next(h['hash_string'] for h in description['type_hashes'] if h['type_name'] == msgtype)


def test_record_then_play_keeps_contents_definitions_timing_and_qos(tmp_path, ros_env):
    bag, rc, log = record_sample(tmp_path, ros_env, 'bag')
    assert rc == 0, log
    metadata = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert metadata['version'] == 9 and metadata['storage_identifier'] == 'mcap'
    topics = {t['topic_metadata']['name']: t for t in metadata['topics_with_message_count']}
    assert sorted(topics) == ALL_TOPICS, log
    for name, entry in topics.items():
        assert entry['topic_metadata']['type_description_hash'] == installed_type_hash(entry['topic_metadata']['type'])
    qos = {name: entry['topic_metadata']['offered_qos_profiles'][0] for name, entry in topics.items()}
    assert qos['/uav0/map']['durability'] == qos['/mission/state']['durability'] == 'transient_local'
    assert qos['/uav0/camera/image_raw']['reliability'] == 'best_effort'
    assert qos['/uav0/comms/out']['reliability'] == 'reliable' and qos['/uav0/comms/out']['durability'] == 'volatile'

    check_contents(read_with_rosbags(bag))
    decoded, schemas = read_with_mcap(bag / 'bag.mcap')
    check_contents(decoded)
    comms_schema = schemas['/uav0/comms/out']
    assert comms_schema.name == 'uav_ipp_msgs/msg/CommsPacket' and comms_schema.encoding == 'ros2msg'
    assert 'MSG: uav_ipp_msgs/MeasurementPatch' in comms_schema.data.decode()

    # play at twice the speed (with /clock) into a second recorder stopped by SIGTERM
    replay, replay_log = tmp_path / 'replay', tmp_path / 'replay.log'
    recorder = start([BIN / 'record', '-o', replay], ros_env, replay_log)
    player = None
    try:
        wait_for(lambda: 'recording to' in replay_log.read_text(), 30, 'the second recorder')
        player = subprocess.run([str(BIN / 'play'), str(bag), '--rate', '2', '--clock', '20', '--delay', '0.5',
                                 '--wait-for-subscribers', '30'],
                                env=ros_env, capture_output=True, text=True, timeout=60)
        assert player.returncode == 0, player.stdout + player.stderr
        assert stop(recorder, signal.SIGTERM) == 0, replay_log.read_text()
    finally:
        kill_all(recorder)
    original, replayed = BagReader(bag), BagReader(replay)
    assert sorted(replayed.topics) == sorted(ALL_TOPICS + ['/clock']), replay_log.read_text()
    sent_t0 = min(m.timestamp for m in original.messages())
    got_t0 = min(m.timestamp for m in replayed.messages(ALL_TOPICS))
    residuals = []
    for topic in ALL_TOPICS:
        sent = list(original.messages([topic]))
        got = list(replayed.messages([topic]))
        assert [m.data for m in got] == [m.data for m in sent], topic  # raw bytes, unchanged
        assert replayed.topics[topic].transient_local == original.topics[topic].transient_local, topic
        assert replayed.topics[topic].reliable == original.topics[topic].reliable, topic
        # each message at (its original time since the first message) / rate, on one timeline for all topics
        residuals += [(g.timestamp - got_t0 - (s.timestamp - sent_t0) / 2) / 1e9 for s, g in zip(sent, got)]
    residuals = np.abs(residuals)
    # end-to-end (player sleep + DDS + recorder stamp) on a shared 2-core machine: typically ~2 ms
    assert np.median(residuals) < 0.03 and residuals.max() < 0.15, residuals
    clock = [replayed.decode(m).clock for m in replayed.messages(['/clock'])]
    clock_ns = np.array([c.sec * 10**9 + c.nanosec for c in clock])
    times = [m.timestamp for m in original.messages()]
    assert len(clock_ns) >= 5 and np.all(np.diff(clock_ns) >= 0)
    assert times[0] <= clock_ns[0] and clock_ns[-1] <= times[-1]


def test_a_bad_regex_parameter_is_refused_without_a_traceback(tmp_path, ros_env):
    """`record --regex '['` is refused at parse time (uav_ipp_train/test/test_cli_validation.py); the same value
    as a ROS parameter is refused when the node starts: exit 2, a clear line, no bag."""
    for command in ([BIN / 'record', '-o', tmp_path / 'bag', '--ros-args', '-p', "regex:='['"],
                    [BIN / 'play', tmp_path / 'none', '--exclude', '(']):
        result = subprocess.run([str(part) for part in command], env=ros_env, capture_output=True, text=True,
                                timeout=60)
        assert result.returncode == 2 and 'is not a regular expression' in result.stderr, result.stderr
        assert 'Traceback' not in result.stderr
    assert not (tmp_path / 'bag').exists()


def test_killed_recorder_leaves_a_readable_mcap_that_recovers(tmp_path, ros_env):
    bag, rc, log = record_sample(tmp_path, ros_env, 'killed', signal.SIGKILL, flush_period=0.3)
    assert rc == -signal.SIGKILL
    assert not (bag / 'metadata.yaml').exists()  # never finalized
    decoded, _ = read_with_mcap(bag / 'killed.mcap', seeking=False)  # the mcap library, up to the cut
    check_contents(decoded)
    partial = BagReader(bag)
    assert not partial.complete and partial.message_count == sum(len(v) for v in decoded.values())
    recovered = tmp_path / 'recovered'
    result = subprocess.run([str(BIN / 'record'), '--recover', str(bag), '-o', str(recovered)], env=ros_env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    check_contents(read_with_rosbags(recovered))
    assert BagReader(recovered).complete


def test_analyze_without_patches_fuses_agent_maps_and_reports_bad_input(tmp_path, capsys):
    """A bag written directly (no graph): truth and two agent maps only; and a missing bag is an error."""
    store = get_typestore(Stores.ROS2_JAZZY)
    grid_cls, info_cls = store.types['nav_msgs/msg/OccupancyGrid'], store.types['nav_msgs/msg/MapMetaData']
    header_cls, time_cls = store.types['std_msgs/msg/Header'], store.types['builtin_interfaces/msg/Time']
    pose_cls, point_cls = store.types['geometry_msgs/msg/Pose'], store.types['geometry_msgs/msg/Point']
    quat_cls = store.types['geometry_msgs/msg/Quaternion']

    def grid(values):
        info = info_cls(map_load_time=time_cls(sec=0, nanosec=0), resolution=0.5, width=8, height=8,
                        origin=pose_cls(position=point_cls(x=0.0, y=0.0, z=0.0),
                                        orientation=quat_cls(x=0.0, y=0.0, z=0.0, w=1.0)))
        return store.serialize_cdr(grid_cls(header=header_cls(stamp=time_cls(sec=0, nanosec=0), frame_id='map'),
                                            info=info, data=values.astype(np.int8).ravel()), grid_cls.__msgtype__)

    truth = np.zeros((8, 8), np.int8)
    truth[:4] = 100
    map0 = np.full((8, 8), -1, np.int8)
    map0[:, :4] = np.where(truth[:, :4] > 0, 90, 20)
    map1 = np.full((8, 8), 50, np.int8)
    map1[:, 4:] = np.where(truth[:, 4:] > 0, 99, 1)
    latched = [make_qos(depth=1, durability=1)]
    with BagWriter(tmp_path / 'maps_only') as writer:
        for topic, values in (('/ground_truth/map', truth), ('/uav0/map', map0), ('/uav1/map', map1)):
            writer.add_topic(topic, 'nav_msgs/msg/OccupancyGrid', latched)
            writer.write(topic, 1_000, grid(values))
    out = tmp_path / 'analysis'
    assert analyze_main([str(tmp_path / 'maps_only'), '-o', str(out)]) == 0
    report = json.loads((out / 'metrics.json').read_text())
    assert report['fused_map_source'] == 'agent_maps' and report['curves'] == {}
    with np.load(out / 'maps.npz') as maps:
        fused = maps['fused_logodds']
        assert np.all(fused[:, :4] == maps['uav0_logodds'][:, :4])
        assert np.all(fused[:, 4:] == maps['uav1_logodds'][:, 4:])
        expected = mission_metrics(fused, (truth >= 50).astype(np.uint8), (truth >= 50).astype(np.float32), fused != 0)
    assert report['final'] == pytest.approx(expected)
    assert report['final']['f1'] == 1.0 and report['final']['covered_area'] == 1.0

    assert analyze_main([str(tmp_path / 'no_such_bag'), '-o', str(out)]) == 1
    assert 'no such bag' in capsys.readouterr().err


def test_unknown_types_and_unreadable_files_are_clear_errors(tmp_path):
    from uav_ipp_train.data.bag_io import BagError, MessageTypes, UnknownMessageType
    types = MessageTypes()
    with pytest.raises(UnknownMessageType, match="package 'no_such_pkg' is not installed"):
        types.definition('no_such_pkg/msg/Thing')
    with pytest.raises(UnknownMessageType, match='no definition'):
        types.definition('uav_ipp_msgs/msg/NoSuchMessage')
    assert types.type_hash('uav_ipp_msgs/msg/Transition') == installed_type_hash('uav_ipp_msgs/msg/Transition')
    (tmp_path / 'junk.mcap').write_bytes(b'\x89MCAP0\r\n' + b'\x00' * 40)
    with pytest.raises(BagError, match='not a readable mcap'):
        BagReader(tmp_path / 'junk.mcap')
    (tmp_path / 'empty_dir').mkdir()
    with pytest.raises(BagError, match='no .mcap file'):
        BagReader(tmp_path / 'empty_dir')
    with pytest.raises(BagError, match='exists already'):  # never overwrites a recording
        BagWriter(tmp_path / 'empty_dir')


def test_a_topic_of_the_wrong_type_is_skipped_with_a_warning_by_every_reader(tmp_path, capsys, ros_env):
    """An outside node's std_msgs/String on /mission/state and /uav0/comms/out: the recorder records only the
    mission's type, and analyze / collector --from-bag / play skip a wrong-typed topic with a warning."""
    store = get_typestore(Stores.ROS2_JAZZY)
    string_cls = store.types['std_msgs/msg/String']
    with BagWriter(tmp_path / 'mistyped') as writer:
        for topic in ('/mission/state', '/uav0/comms/out'):
            writer.add_topic(topic, 'std_msgs/msg/String')
            writer.write(topic, 1_000, store.serialize_cdr(string_cls(data='not a mission'), 'std_msgs/msg/String'))
    reader = BagReader(tmp_path / 'mistyped')
    assert reader.mistyped == {'/mission/state': ('std_msgs/msg/String', 'uav_ipp_msgs/msg/MissionState'),
                               '/uav0/comms/out': ('std_msgs/msg/String', 'uav_ipp_msgs/msg/CommsPacket')}
    assert list(reader.decoded()) == []
    assert 'skipped' in capsys.readouterr().err
    out = tmp_path / 'analysis'
    assert analyze_main([str(tmp_path / 'mistyped'), '-o', str(out)]) == 0
    report = json.loads((out / 'metrics.json').read_text())
    assert set(report['skipped_topics']) == {'/mission/state', '/uav0/comms/out'}
    result = subprocess.run([str(BIN / 'collector'), '--from-bag', str(tmp_path / 'mistyped'), '-o',
                             str(tmp_path / 'episodes')], env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and 'Traceback' not in result.stderr, result.stderr
    assert 'skipped' in result.stderr
    # the recorder, live: a String publisher on /mission/state first, the mission's publisher afterwards
    import rclpy
    from std_msgs.msg import String
    from uav_ipp_msgs.msg import MissionState
    recorder = start([BIN / 'record', '-o', tmp_path / 'live', '--discovery-period', '0.2'], ros_env,
                     tmp_path / 'record.log')
    nodes, contexts = [], []
    for name in ('outsider', 'sim'):  # two participants: one DDS participant cannot offer both types of a topic
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=int(ros_env['ROS_DOMAIN_ID']))
        contexts.append(context)
        nodes.append(rclpy.create_node(name, context=context))
    try:
        bad = nodes[0].create_publisher(String, '/mission/state', 10)
        wait_for(lambda: 'not recorded' in (tmp_path / 'record.log').read_text(), 30, 'the recorder to refuse it')
        good = nodes[1].create_publisher(MissionState, '/mission/state', 10)
        wait_for(lambda: bad.get_subscription_count() == 0 and good.get_subscription_count() > 0, 30,
                 'the recorder to subscribe to the mission type')
        for _ in range(5):
            bad.publish(String(data='noise'))
            good.publish(MissionState(step=3, seed=7))
            time.sleep(0.1)
        time.sleep(1.0)
    finally:
        assert stop(recorder) == 0
        for node, context in zip(nodes, contexts):
            node.destroy_node()
            rclpy.shutdown(context=context)
    live = BagReader(tmp_path / 'live')
    assert live.topics['/mission/state'].msgtype == 'uav_ipp_msgs/msg/MissionState' and not live.mistyped
    assert [msg.step for _, msg in live.decoded(['/mission/state'])][:1] == [3]


@pytest.mark.parametrize('keep', [0.3, 0.6, 0.9, 0.999])
def test_a_finalized_bag_cut_at_any_byte_is_read_up_to_its_last_complete_message(tmp_path, keep):
    """A copy interrupted or a full disk cuts a finalized bag anywhere: it reads like a killed recorder's bag
    (complete False, the intact prefix of its messages), never an error."""
    store = get_typestore(Stores.ROS2_JAZZY)
    string_cls = store.types['std_msgs/msg/String']
    full = tmp_path / 'full'
    with BagWriter(full, compression='none') as writer:
        writer.add_topic('/chatter', 'std_msgs/msg/String')
        for i in range(400):
            writer.write('/chatter', 1_000 + i, store.serialize_cdr(string_cls(data=f'message {i:04d}'),
                                                                    'std_msgs/msg/String'))
            if i % 50 == 49:
                writer.flush()
    cut = tmp_path / 'cut'
    cut.mkdir()
    (cut / 'metadata.yaml').write_bytes((full / 'metadata.yaml').read_bytes())
    (mcap,) = full.glob('*.mcap')
    data = mcap.read_bytes()
    (cut / mcap.name).write_bytes(data[:int(len(data) * keep)])
    reader = BagReader(cut)
    assert not reader.complete and reader.truncated_bytes > 0
    texts = [msg.data for _, msg in reader.decoded(['/chatter'])]
    assert texts == [f'message {i:04d}' for i in range(len(texts))]        # an intact prefix, in order
    assert 0 < len(texts) <= 400 if keep > 0.5 else len(texts) < 400
