"""Run one mission as a ROS 2 graph of separate OS processes, without `ros2 launch` (`mission`).

The graph (`mission_graph`, also what launch/mission.launch.py of this package expresses for full
ROS installs): sim_node, comms_relay, and one agent_node per UAV in namespace /uavN, all reading the
same mission YAML (`--params-file`) plus their node parameters. Every process runs on loopback
(`loopback.loopback_env`: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, the loopback Fast DDS profile) and the run's
ROS_DOMAIN_ID. The launcher waits for the sim to end the mission, stops every process (SIGINT, then SIGTERM,
then SIGKILL as a last resort), and writes a run folder:

  mission.yaml          the mission every node used (the input with --set overrides applied)
  logs/<process>.log    each process's output
  processes.json        command, pid, exit code, CPU seconds and peak RSS per process, wall times
  mission_record.npz    the sim's record (truth, global map, true paths, entropies, step latencies)
  agents/uavN.npz       each agent's final belief, path, decisions and rejection counters
  comms.json            the relay's counters and packet sizes
  metrics.json, report.png   (uav_ipp_train.bringup.mission_report; skipped with --no-report)
  bag/                  with --record: a rosbag2 (mcap) of the mission topics (the `record` node)

Exit code 0 when the mission finished, 1 when it was aborted or timed out, 2 on a usage error. A run folder
holds one mission: `mission` refuses an existing --run-dir that is not empty (exit 2, before any process
starts), and `MissionLauncher.start` refuses a folder that already holds logs, a bag or records.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import os
import pathlib
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Iterator

from ament_index_python.packages import get_package_prefix, get_package_share_directory

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.mission import MissionConfig, MissionConfigError, apply_overrides, load_mission
from uav_ipp_agent.team_auth import TeamKeyError, create_key_file, load_key
from uav_ipp_train.bringup.loopback import loopback_env

DOMAIN_LEASE_DIR = pathlib.Path(tempfile.gettempdir()) / 'uav-ipp-ros-domains'


@contextlib.contextmanager
def lease_ros_domain(preferred: int | None = None) -> Iterator[int]:
    """A ROS_DOMAIN_ID in 1..100 that no other lease on this machine holds, for the block's duration.

    A lease is an exclusive flock on DOMAIN_LEASE_DIR/<id>.lock (released when the holder exits, even
    killed), so concurrent test runs and launcher runs on one machine never share a domain: DDS on
    loopback isolates graphs only by domain. The search starts at `preferred` (default: from the pid)."""
    DOMAIN_LEASE_DIR.mkdir(parents=True, exist_ok=True)
    start = os.getpid() if preferred is None else int(preferred)
    for k in range(100):
        domain = (start + k - 1) % 100 + 1
        fd = os.open(DOMAIN_LEASE_DIR / f'{domain}.lock', os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        try:
            yield domain
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        return
    raise RuntimeError(f'all ROS domains 1..100 are leased (locks in {DOMAIN_LEASE_DIR})')


def default_mission_file() -> str:
    """The shipped mission YAML (share/uav_ipp_agent/config/mission.yaml)."""
    return os.path.join(get_package_share_directory('uav_ipp_agent'), 'config', 'mission.yaml')


@dataclass(frozen=True)
class GraphOptions:
    """Node parameters of a mission graph beyond the mission YAML."""

    planner: str = 'coma'          # what agent_node flies by default: the shipped policy
    policy_path: str = ''
    encoder_path: str = ''
    drop_probability: float = 0.0
    latency: float = 0.0
    goal_timeout: float = 5.0
    round_timeout: float = 2.0
    comms_wait_timeout: float = 3.0
    startup_timeout: float = 60.0
    min_step_period: float = 0.0  # wall s per step at least (0: as fast as the agents answer)
    extra_subscribers: int = 0    # observers (the bag recorder) the sim waits for before it starts
    output_dir: str = ''          # run folder: records are written there when set
    mode: str = 'lockstep'        # lockstep | drivers (sim_node streams like real drivers; docs/drivers.md)
    real_time_factor: float = 4.0  # drivers mode: sim seconds per wall second
    sim_timeout: float = 10.0     # agents and relay end (records written) after this long without the sim
    team_key_file: str = ''       # the key file every node signs and checks with, '' = none (resolved by team_key())


@dataclass(frozen=True)
class NodeSpec:
    """One process of the graph: what `ros2 run` / launch_ros.actions.Node needs."""

    label: str                    # process label (log file name): sim, comms_relay, uav0, ...
    package: str
    executable: str
    node_name: str
    namespace: str = ''
    parameters: dict = field(default_factory=dict)


def mission_graph(config: MissionConfig, options: GraphOptions) -> list[NodeSpec]:
    """The processes of one mission: sim, relay, one agent per UAV (the launch file uses this too)."""
    out = options.output_dir
    if options.mode not in ('lockstep', 'drivers'):
        raise MissionConfigError(f"mode: {options.mode!r} is not 'lockstep' or 'drivers'")
    drivers = options.mode == 'drivers'
    sim = {'mode': options.mode, 'goal_timeout': options.goal_timeout, 'startup_timeout': options.startup_timeout,
           'min_step_period': options.min_step_period, 'extra_subscribers': options.extra_subscribers}
    relay = {'mode': options.mode, 'drop_probability': options.drop_probability, 'latency': options.latency,
             'round_timeout': options.round_timeout, 'sim_timeout': options.sim_timeout}
    if drivers:
        sim['real_time_factor'] = options.real_time_factor
        # a goal answers an image; under load it reaches the sim a while later: two wall seconds, in sim seconds
        sim['max_goal_age'] = 2.0 * max(1.0, float(options.real_time_factor))
        relay['use_sim_time'] = True
    if out:
        sim['record_path'] = os.path.join(out, 'mission_record.npz')
        relay['record_path'] = os.path.join(out, 'comms.json')
    if options.team_key_file:
        sim['team_key_file'] = relay['team_key_file'] = options.team_key_file
    specs = [NodeSpec('sim', 'uav_ipp_sim', 'sim_node', 'sim', '', sim),
             NodeSpec('comms_relay', 'uav_ipp_sim', 'comms_relay', 'comms_relay', '', relay)]
    for i in range(config.n_agents):
        agent = {'uav_id': i, 'planner': options.planner, 'comms_wait_timeout': options.comms_wait_timeout,
                 'mode': options.mode, 'sim_timeout': options.sim_timeout}
        if drivers:
            agent['use_sim_time'] = True  # the agent's clock is the sim's /clock, as on a real UAV's drivers
            # /clock reaches a busy agent late: tolerate one wall second of it, in sim seconds
            agent['max_stamp_age'] = max(1.0, float(options.real_time_factor))
        if options.policy_path:
            agent['policy_path'] = options.policy_path
        if options.team_key_file:
            agent['team_key_file'] = options.team_key_file
        if options.encoder_path:
            agent['encoder_path'] = options.encoder_path
        if out:
            agent['output_dir'] = os.path.join(out, 'agents')
        specs.append(NodeSpec(f'uav{i}', 'uav_ipp_agent', 'agent_node', 'agent', f'/uav{i}', agent))
    return specs


# The arguments of launch/mission.launch.py: the GraphOptions fields a launch user may set, with the same
# defaults as the `mission` launcher ('mission' is the YAML; empty means the shipped one).
LAUNCH_ARGUMENTS = ('mission', 'planner', 'policy_path', 'encoder_path', 'drop_probability', 'latency',
                    'goal_timeout', 'round_timeout', 'comms_wait_timeout', 'startup_timeout', 'min_step_period',
                    'output_dir', 'mode', 'real_time_factor', 'sim_timeout', 'team_key_file')

NO_TEAM_KEY = 'none'   # team_key_file value (launch argument, --team-key) for an explicitly unauthenticated graph


def team_key(requested: str, folder: str) -> str:
    """The team key file a graph runs with: `requested` when it names one (checked), a fresh key written to
    `folder`/team.key when it is '' (the default: every run is authenticated with its own key), '' for
    NO_TEAM_KEY. MissionConfigError when the named file is not a usable key."""
    if requested == NO_TEAM_KEY:
        return ''
    if requested:
        try:
            load_key(requested)
        except TeamKeyError as error:
            raise MissionConfigError(str(error)) from None
        return os.path.abspath(requested)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, 'team.key')
    try:
        return create_key_file(path)
    except FileExistsError:   # an earlier run's key (what its bag's tags are checked with): never replaced
        raise MissionConfigError(f'{path} already exists (an earlier run\'s team key): use a new folder, or '
                                 f'pass it explicitly to reuse it') from None


def launch_argument_defaults() -> dict[str, str]:
    """name -> default (as the string a launch argument holds) of every LAUNCH_ARGUMENTS entry."""
    defaults = GraphOptions()
    return {name: ('' if name == 'mission' else str(getattr(defaults, name))) for name in LAUNCH_ARGUMENTS}


def graph_options_from_arguments(values: dict[str, str]) -> GraphOptions:
    """GraphOptions from launch-argument strings (missing ones keep their defaults); MissionConfigError
    names an argument that does not parse."""
    fields = {f.name: f for f in dataclasses.fields(GraphOptions)}
    options = {}
    for name, text in values.items():
        if name == 'mission' or name not in fields:
            continue
        kind = type(getattr(GraphOptions(), name))
        try:
            options[name] = kind(text)
        except ValueError as error:
            raise MissionConfigError(f'launch argument {name}:={text!r}: {error}') from None
    return GraphOptions(**options)


def executable_path(package: str, executable: str) -> pathlib.Path:
    """Where `ros2 run package executable` finds it (lib/<package>/<executable>)."""
    return pathlib.Path(get_package_prefix(package)) / 'lib' / package / executable


def _ros_value(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return str(value)


def enclave(label: str) -> str:
    """The SROS2 enclave of a graph process (scripts/sros2_keystore.sh makes one per label); ROS uses it only
    with ROS_SECURITY_ENABLE=true, on a full install (docs/security.md)."""
    return f'/uav_ipp/{label}'


def node_command(spec: NodeSpec, mission_file: str) -> list[str]:
    """The command line of one node process."""
    command = [str(executable_path(spec.package, spec.executable)), '--ros-args', '--enclave', enclave(spec.label),
               '-r', f'__node:={spec.node_name}']
    if spec.namespace:
        command += ['-r', f'__ns:={spec.namespace}']
    command += ['--params-file', mission_file]
    for key, value in spec.parameters.items():
        command += ['-p', f'{key}:={_ros_value(value)}']
    return command


# ---- mission YAML ---------------------------------------------------------------------------------

def prepare_mission(source: str, overrides=()) -> tuple[MissionConfig, dict]:
    """The validated mission from a YAML file plus KEY=VALUE overrides, and the ROS parameter-file
    dict that gives every node exactly that mission."""
    config = apply_overrides(load_mission(source), overrides)
    plain = config.to_dict()
    if not plain.get('start_nodes'):
        plain.pop('start_nodes', None)  # ROS parameter files cannot carry an empty list
    return config, {'/**': {'ros__parameters': {'mission': plain}}}


# ---- processes ------------------------------------------------------------------------------------

AGENT_MIB = 250       # measured peak RSS of one agent_node (bench_graph: ~206 MiB) plus headroom
GRAPH_MIB = 400       # the sim, the relay and the launcher together


def memory_available_mib() -> float:
    """MemAvailable of this machine (MiB), or inf where /proc/meminfo does not say."""
    try:
        for line in pathlib.Path('/proc/meminfo').read_text().splitlines():
            if line.startswith('MemAvailable:'):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return float('inf')


def team_fits(n_agents: int) -> str:
    """'' when a graph of n_agents processes fits this machine's free memory, else why not."""
    need, have = GRAPH_MIB + AGENT_MIB * n_agents, memory_available_mib()
    if need > have:
        return (f'{n_agents} agent processes need about {need:.0f} MiB, this machine has {have:.0f} MiB available '
                f'(--force starts them anyway)')
    return ''


def process_usage(pid: int) -> dict:
    """CPU seconds (user + system) and peak / current RSS (MiB) of a live process, from /proc."""
    usage = {}
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        ticks = os.sysconf('SC_CLK_TCK')
        usage['cpu_s'] = (int(fields[11]) + int(fields[12])) / ticks
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith(('VmHWM:', 'VmRSS:')):
                    name, value = line.split(':')
                    usage['peak_rss_mib' if name == 'VmHWM' else 'rss_mib'] = int(value.split()[0]) / 1024
    except (OSError, IndexError, ValueError):
        pass
    return usage


class MissionLauncher:
    """Start the graph's processes, wait for the mission to end, stop them cleanly."""

    def __init__(self, run_dir: pathlib.Path, mission_file: str, specs: list[NodeSpec], domain_id: int,
                 record: bool = False):
        self.run_dir = run_dir
        self.mission_file = mission_file
        self.specs = list(specs)
        self.domain_id = domain_id
        self.record = record
        self.processes: dict[str, subprocess.Popen] = {}
        self.commands: dict[str, list[str]] = {}
        self.usage: dict[str, dict] = {}
        self.exit_codes: dict[str, int | None] = {}
        self.times: dict[str, float] = {}
        self._logs = []

    def env(self) -> dict:
        return loopback_env(self.domain_id, PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')

    def _spawn(self, label: str, command: list[str]):
        log = open(self.run_dir / 'logs' / f'{label}.log', 'x')   # 'x': never truncate an earlier run's log
        self._logs.append(log)
        self.commands[label] = command
        self.processes[label] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=self.env(),
                                                 stdin=subprocess.DEVNULL, start_new_session=True)

    def start(self):
        """Spawn every process; MissionConfigError, before any starts, when the run folder already holds an
        earlier run's logs/, bag/ or records (a run folder holds one mission: `mission` refuses a used one)."""
        taken = [name for name in ('logs', 'bag', 'processes.json', 'mission_record.npz', 'agents', 'comms.json')
                 if (self.run_dir / name).exists()]
        if taken:
            raise MissionConfigError(f'run folder {self.run_dir} already holds an earlier run\'s {", ".join(taken)}: '
                                     'name a new folder')
        (self.run_dir / 'logs').mkdir(parents=True)
        self.times['spawn'] = time.time()
        if self.record:
            recorder = executable_path('uav_ipp_train', 'record')
            self._spawn('recorder', [str(recorder), '-o', str(self.run_dir / 'bag')])
        for spec in self.specs:
            self._spawn(spec.label, node_command(spec, self.mission_file))
        self.write_processes()

    def wait(self, timeout: float) -> int | None:
        """Wait for the sim to exit (the mission's end); its exit code, or None on timeout or when a
        node refused to start (exit code 2: bad configuration or policy; the mission cannot run)."""
        sim = self.processes['sim']
        deadline = time.monotonic() + timeout
        reported = set()
        while time.monotonic() < deadline:
            code = sim.poll()
            for label, process in self.processes.items():
                if label not in reported and label != 'sim' and process.poll() is not None:
                    reported.add(label)
                    log = self.run_dir / 'logs' / f'{label}.log'
                    print(f'mission: {label} exited early with code {process.returncode} (log: {log})',
                          file=sys.stderr)
                    if process.returncode != 0:
                        print(f'mission: {label}: {self.last_error_line(label)}', file=sys.stderr)
                    if process.returncode == 2:
                        return None
            agents = [p for label, p in self.processes.items() if label.startswith('uav')]
            if code is None and agents and all(p.poll() is not None for p in agents):
                print('mission: every agent has ended while the sim has not: stopping the graph', file=sys.stderr)
                return None
            if code is not None:
                self.times['mission_end'] = time.time()
                if code != 0:
                    print(f'mission: sim: {self.last_error_line("sim")}', file=sys.stderr)
                return code
            for label, process in self.processes.items():  # sample CPU / RSS while they are alive
                if process.poll() is None:
                    self.usage.setdefault(label, {}).update(process_usage(process.pid))
            time.sleep(0.1)
        return None

    def last_error_line(self, label: str) -> str:
        """The node's own last error line from its log (or its last line)."""
        self._logs[list(self.processes).index(label)].flush()
        log = self.run_dir / 'logs' / f'{label}.log'
        lines = [line for line in log.read_text(errors='replace').splitlines() if line.strip()] if log.is_file() else []
        program = next((spec.executable for spec in self.specs if spec.label == label), label)
        own = [line for line in lines if line.startswith(f'{program}:')]     # what the node itself says
        logged = [line for line in lines if line.startswith('[ERROR]')]      # its ROS logger's errors
        errors = [line for line in lines if 'error' in line.lower()]
        return (own or logged or errors or lines or ['(no output)'])[-1]

    def stop(self, grace: float = 5.0):
        """SIGINT every process (the recorder last), then SIGTERM, then SIGKILL."""
        for label, process in self.processes.items():
            if process.poll() is None:
                self.usage.setdefault(label, {}).update(process_usage(process.pid))
        order = [label for label in self.processes if label != 'recorder'] + \
                [label for label in self.processes if label == 'recorder']
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
            alive = [label for label in order if self.processes[label].poll() is None]
            if not alive:
                break
            for label in alive:
                try:
                    self.processes[label].send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            for label in alive:
                try:
                    self.processes[label].wait(timeout=max(deadline - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    pass
            if sig != signal.SIGINT:
                print(f'mission: {alive} ignored SIGINT: sent {signal.Signals(sig).name}', file=sys.stderr)
        self.times['stopped'] = time.time()
        for label, process in self.processes.items():
            self.exit_codes[label] = process.poll()
        for log in self._logs:
            log.close()
        self.write_processes()

    def write_processes(self):
        info = {'domain_id': self.domain_id, 'times': self.times,
                'processes': {label: {'pid': p.pid, 'command': shlex.join(self.commands[label]),
                                      'exit_code': self.exit_codes.get(label), **self.usage.get(label, {})}
                              for label, p in self.processes.items()}}
        with atomic_write(self.run_dir / 'processes.json', 'w') as f:
            json.dump(info, f, indent=2)


# ---- CLI ------------------------------------------------------------------------------------------
