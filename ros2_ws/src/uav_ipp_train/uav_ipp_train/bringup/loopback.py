"""The environment that keeps a ROS 2 process on this machine: DDS discovery and sockets on loopback, a chosen
domain. Every process that the launcher, the tests and the benchmarks start gets it (`loopback_env`).

`ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` limits whom a participant announces itself to; the Fast DDS profile
`fastdds_loopback.xml` (its comment says why it is needed) also binds the participant's listening ports to
127.0.0.1. Static peers and a discovery server named by the caller's shell would reach other hosts, so they are
not passed on. tests/test_loopback_sockets.py reads a real node's sockets from /proc and checks both.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

LOOPBACK_PROFILE = Path(__file__).with_name('fastdds_loopback.xml')
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
OFF_HOST_VARIABLES = ('ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER', 'ROS_LOCALHOST_ONLY')


def loopback_env(domain_id: int, base: Mapping[str, str] | None = None, **extra: str) -> dict[str, str]:
    """`base` (default: this process's environment) with loopback-only DDS on `domain_id`, plus `extra`."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in OFF_HOST_VARIABLES}
    env.update({name: str(LOOPBACK_PROFILE) for name in PROFILE_VARIABLES})
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(int(domain_id)), **extra)
    return env
