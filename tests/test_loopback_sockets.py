"""The environment every test, demo and benchmark process gets keeps DDS on loopback, sockets included: two real
rclpy processes exchange messages, and every socket they bind to a fixed port (the RTPS discovery and data ports
of their domain among them) is bound to 127.0.0.1. Without the Fast DDS profile of `bringup/loopback.py` those
ports listen on every interface."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from uav_ipp_train.bringup.loopback import LOOPBACK_PROFILE

TALKER = '''
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('loopback_talker')
pub = node.create_publisher(String, 'loopback_check', 10)
node.create_timer(0.05, lambda: pub.publish(String(data='hi')))
rclpy.spin(node)
'''
LISTENER = '''
import json, time
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('loopback_listener')
got = []
node.create_subscription(String, 'loopback_check', lambda m: got.append(m.data), 10)
end = time.monotonic() + 30
while len(got) < 5 and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
print(json.dumps({'received': len(got)}), flush=True)
time.sleep(30)   # stay alive while the test reads this process's sockets
'''
LOOPBACK = {'0100007F', '00000000000000000000000001000000', '0000000000000000FFFF00000100007F'}


def _sockets(pid: int) -> list[tuple[str, int]]:
    """(local address as /proc/net shows it, port) of every UDP and TCP socket the process holds."""
    inodes = set()
    for fd in Path(f'/proc/{pid}/fd').iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith('socket:['):
            inodes.add(link[8:-1])
    found = []
    for table in ('udp', 'udp6', 'tcp', 'tcp6'):
        for line in Path(f'/proc/net/{table}').read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                address, port = fields[1].split(':')
                found.append((address, int(port, 16)))
    return found


def test_dds_processes_exchange_messages_and_bind_fixed_ports_to_loopback_only(ros_env, ros_domain_id):
    assert ros_env['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(LOOPBACK_PROFILE) and LOOPBACK_PROFILE.is_file()
    assert not {'ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER'} & set(ros_env)
    ephemeral_low = int(Path('/proc/sys/net/ipv4/ip_local_port_range').read_text().split()[0])
    talker = subprocess.Popen([sys.executable, '-c', TALKER], env=ros_env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    listener = subprocess.Popen([sys.executable, '-c', LISTENER], env=ros_env, stdout=subprocess.PIPE, text=True)
    try:
        assert json.loads(listener.stdout.readline())['received'] >= 5
        time.sleep(0.5)
        domain_ports = range(7400 + 250 * ros_domain_id, 7400 + 250 * (ros_domain_id + 1))
        for process in (talker, listener):
            sockets = _sockets(process.pid)
            assert any(port in domain_ports for _, port in sockets), sockets   # the participant's RTPS ports
            fixed = [(address, port) for address, port in sockets if port < ephemeral_low]
            assert fixed and all(address in LOOPBACK for address, _ in fixed), fixed
    finally:
        for process in (talker, listener):
            process.kill()
            process.wait(timeout=10)
