"""Shared fixtures: every ROS process a test starts stays on loopback, on a domain of its own."""
import itertools
import os

import pytest

_domain_offsets = itertools.count(1)


def _base_domain() -> int:
    return int(os.environ.get('UAV_IPP_TEST_DOMAIN_BASE', os.environ.get('ROS_DOMAIN_ID', '40')))


@pytest.fixture(autouse=True, scope='session')
def _loopback_only():
    """Refuse to run if DDS discovery could leave the loopback interface."""
    if os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST':
        pytest.exit('run the tests through `make test` (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unset)', 2)
    from uav_ipp_train.bringup.loopback import LOOPBACK_PROFILE, OFF_HOST_VARIABLES, PROFILE_VARIABLES
    for name in OFF_HOST_VARIABLES:   # the tests' own rclpy participants stay on loopback too
        os.environ.pop(name, None)
    os.environ.update({name: str(LOOPBACK_PROFILE) for name in PROFILE_VARIABLES})


@pytest.fixture
def ros_domain_id():
    """A ROS_DOMAIN_ID for one test, leased machine-wide: no concurrent test (of this run or another
    run on the machine) or launcher run gets the same one while the test lasts."""
    from uav_ipp_train.bringup.launcher import lease_ros_domain
    with lease_ros_domain(_base_domain() + next(_domain_offsets)) as domain:
        yield domain


@pytest.fixture
def ros_env(ros_domain_id) -> dict:
    """Environment for child processes: loopback discovery, the test's own domain, unbuffered output."""
    return _child_env(ros_domain_id)


@pytest.fixture(scope='module')
def module_ros_env():
    """`ros_env` on a domain leased for a whole test module (a reference run its tests share)."""
    from uav_ipp_train.bringup.launcher import lease_ros_domain
    with lease_ros_domain(_base_domain() + next(_domain_offsets)) as domain:
        yield _child_env(domain)


def _child_env(domain: int) -> dict:
    from uav_ipp_train.bringup.loopback import loopback_env
    return loopback_env(domain, PYTHONUNBUFFERED='1')
