"""MissionWorkers: missions stepped by worker processes give BatchedMissions' arrays bit for bit; failures of
a worker become clear WorkerErrors; nothing is left in /dev/shm."""
import glob
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from uav_ipp_agent.mission import apply_overrides, load_mission
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.mission_workers import MissionWorkers, WorkerError, reset_worlds, step_worlds

OBSERVATIONS = ('action_masks', 'actor_observations', 'critic_state', 'interest_entropy', 'interest_totals')


@pytest.fixture(scope='module')
def configs():
    base = load_mission()
    return base, apply_overrides(base, ['scenario.name=corner'])


def leftover_buffers() -> list[str]:
    return glob.glob('/dev/shm/uav-ipp-missions-*')


def fly_and_record(world, seeds, steps: int) -> dict[str, list[np.ndarray]]:
    """Reset, then `steps` steps with random allowed actions drawn from a fixed generator; every output."""
    rng = np.random.default_rng(7)
    world.reset(seeds)
    record: dict[str, list[np.ndarray]] = {}

    def keep(name, value):
        record.setdefault(name, []).append(np.asarray(value))

    for _ in range(steps):
        for name in OBSERVATIONS:
            keep(name, getattr(world, name)())
        keep('encoder_inputs', world.encoder_inputs(32))
        keep('actor_observations_without_lookahead', world.actor_observations(lookahead=False))
        masks = world.action_masks()
        result = world.step(np.argmax(rng.random(masks.shape) * masks, axis=-1))
        for name in ('rewards', 'terminated', 'executed_actions', 'entropy_reduction'):
            keep(name, getattr(result, name))
    return record


def test_worker_processes_step_the_same_missions_bit_for_bit(configs):
    strip, corner = configs
    seeds = [11, 12, 13, 14, 15]
    before = set(leftover_buffers())
    # world 0's encoder inputs of size 32 come through the shared buffer, world 1's through the pipes
    with MissionWorkers([(strip, 5, 32), (corner, 1)], workers=2) as pool:
        assert set(leftover_buffers()) == before   # the buffers' names are gone once the workers mapped them
        for config, world, world_seeds in ((strip, pool.world(0), seeds), (corner, pool.world(1), [21])):
            expected = fly_and_record(BatchedMissions(config, len(world_seeds)), world_seeds, config.budget)
            got = fly_and_record(world, world_seeds, config.budget)
            assert expected.keys() == got.keys()
            for name in expected:
                for step, (a, b) in enumerate(zip(expected[name], got[name])):
                    assert a.dtype == b.dtype and np.array_equal(a, b), f'{name} differs at step {step}'
        # observations are copies: the next step does not change what a caller holds
        held, inputs = pool.world(0).actor_observations(), pool.world(0).encoder_inputs(32)
        copy, inputs_copy = held.copy(), inputs.copy()
        pool.world(0).reset(seeds)
        assert np.array_equal(held, copy) and np.array_equal(inputs, inputs_copy)
        # a size other than the buffer's still answers, through the pipes
        reference = BatchedMissions(strip, 5)
        reference.reset(seeds)
        assert np.array_equal(pool.world(0).encoder_inputs(16), reference.encoder_inputs(16))


def fly_pattern(world, seeds, actions_rng, calls) -> list[np.ndarray]:
    """One episode asking `calls` (name, args) after the reset and after every step; every answer in order."""
    answers = []

    def ask():
        for name, args in calls:
            value = getattr(world, name)(*args)
            answers.extend(value.values() if isinstance(value, dict) else [value])

    world.reset(seeds)
    for _ in range(world.budget):
        ask()
        masks = world.action_masks()
        world.step(np.argmax(actions_rng.random(masks.shape) * masks, axis=-1))
    return answers


def test_a_step_brings_back_what_was_asked_after_the_last_one(configs):
    """After one episode the world knows what its caller asks after a reset and after a step: the next
    episode is one round trip per reset and per step, with the same arrays; another pattern is asked again."""
    strip, _ = configs
    seeds = [31, 32, 33]
    pattern = [('encoder_inputs', (32,)), ('actor_observations', (False,)), ('critic_state', ()),
               ('interest_entropy', ()), ('all_metrics', ([0, 2],))]
    # the buffered actor planes asked with two arguments in one step: only the first is prepared
    other = [('actor_observations', (True,)), ('actor_observations', (False,)), ('actor_observations', (True,)),
             ('lattice_nodes', ()), ('all_metrics', ([1],)), ('encoder_inputs', (16,))]
    reference = BatchedMissions(strip, len(seeds))
    with MissionWorkers([(strip, len(seeds), 32)], workers=2) as pool:
        world = pool.world(0)
        for episode, calls in enumerate([pattern, pattern, other, other]):
            before = pool.round_trips
            expected = fly_pattern(reference, seeds, np.random.default_rng(episode), calls)
            got = fly_pattern(world, seeds, np.random.default_rng(episode), calls)
            assert len(expected) == len(got)
            for i, (a, b) in enumerate(zip(expected, got)):
                assert a.dtype == b.dtype and np.array_equal(a, b), f'episode {episode}: answer {i} differs'
            trips = pool.round_trips - before
            if episode == 1:   # learned: only the reset and the steps go to the workers
                assert trips == 1 + strip.budget
            if episode == 3:   # and the two actor-plane calls after the first, every time
                assert trips == 1 + strip.budget + 2 * strip.budget


def test_worlds_stepped_together_equal_worlds_stepped_alone_and_one_failure_keeps_the_pipes_in_step(configs):
    """step_worlds / reset_worlds send every world's call before reading any answer: the same results as world
    after world (a BatchedMissions among them steps in process); a step that fails in one world is raised after
    the other worlds' answers are read, so the pool goes on serving both."""
    strip, corner = configs
    with MissionWorkers([(strip, 3), (corner, 2)], workers=2) as pool:
        worlds = [pool.world(0), pool.world(1), BatchedMissions(strip, 1)]
        alone = [BatchedMissions(strip, 3), BatchedMissions(corner, 2), BatchedMissions(strip, 1)]
        seeds = [np.array([1, 2, 3]), np.array([4, 5]), np.array([6])]
        reset_worlds(worlds, seeds)
        for world, world_seeds in zip(alone, seeds):
            world.reset(world_seeds)
        rng = np.random.default_rng(3)
        for _ in range(strip.budget):
            actions = [np.argmax(rng.random(w.action_masks().shape) * w.action_masks(), axis=-1) for w in alone]
            together = step_worlds(worlds, actions)
            for world, result, action in zip(alone, together, actions):
                expected = world.step(action)
                assert np.array_equal(result.rewards, expected.rewards)
                assert np.array_equal(result.executed_actions, expected.executed_actions)
            for a, b in zip(worlds, alone):
                assert np.array_equal(a.critic_state(), b.critic_state())
        pool.world(1).reset([7, 8])   # world 0 has spent its budget, world 1 has not
        zeros = [np.zeros((w.n_envs, strip.n_agents), np.int64) for w in worlds[:2]]
        with pytest.raises(WorkerError, match='reset it first'):
            step_worlds(worlds[:2], zeros)
        reset_worlds(worlds[:2], [[1, 2, 3], [4, 5]])
        assert [r.rewards.shape for r in step_worlds(worlds[:2], zeros)] == [(3,), (2,)]
        with pytest.raises(ValueError):   # world 1's actions are refused after world 0's step was sent
            step_worlds(worlds[:2], [zeros[0], np.zeros((5, 5), np.int64)])
        assert [r.rewards.shape for r in step_worlds(worlds[:2], zeros)] == [(3,), (2,)]


def test_a_failing_call_is_a_worker_error_and_the_pool_goes_on(configs):
    strip, _ = configs
    with MissionWorkers([(strip, 2)], workers=2) as pool:
        world = pool.world(0)
        world.reset([1, 2])
        for _ in range(strip.budget):
            world.step(np.zeros((2, strip.n_agents), np.int64))
        with pytest.raises(WorkerError, match='reset it first'):
            world.step(np.zeros((2, strip.n_agents), np.int64))
        world.reset([1, 2])   # the workers are still serving
        assert world.step(np.zeros((2, strip.n_agents), np.int64)).rewards.shape == (2,)
        with pytest.raises(ValueError, match='every mission'):
            world.reset([3], envs=[0])


def test_a_dead_worker_is_named_and_closing_twice_is_harmless(configs):
    strip, _ = configs
    before = set(leftover_buffers())
    pool = MissionWorkers([(strip, 2)], workers=2)
    pool.world(0).reset([1, 2])
    pool._processes[1].kill()
    pool._processes[1].join(timeout=10)
    with pytest.raises(WorkerError, match='worker 1'):
        pool.world(0).reset([1, 2])
    pool.close()
    pool.close()
    with pytest.raises(WorkerError, match='closed'):
        pool.world(0).critic_state()
    assert set(leftover_buffers()) == before


def test_bad_worker_counts_are_rejected(configs):
    strip, _ = configs
    with pytest.raises(ValueError, match='workers'):
        MissionWorkers([(strip, 2)], workers=0)
    with pytest.raises(ValueError, match='at least one mission'):
        MissionWorkers([(strip, 0)], workers=2)
    with pytest.raises(ValueError, match='encoder input size'):
        MissionWorkers([(strip, 2, -1)], workers=2)


def test_ctrl_c_is_the_parents_to_handle_and_the_workers_end_with_it():
    """SIGINT to the whole process group (Ctrl-C at a terminal) while the workers step: the parent's
    KeyboardInterrupt closes the pool, no worker dies with a traceback of its own, and none outlives it."""
    script = textwrap.dedent("""
        import sys
        import numpy as np
        from uav_ipp_agent.mission import load_mission
        from uav_ipp_sim.mission_workers import MissionWorkers
        config = load_mission()
        with MissionWorkers([(config, 2)], workers=2) as pool:
            print(' '.join(str(p.pid) for p in pool._processes), flush=True)
            try:
                while True:
                    pool.world(0).reset([1, 2])
                    for _ in range(config.budget):
                        pool.world(0).step(np.zeros((2, config.n_agents), np.int64))
            except KeyboardInterrupt:
                print('interrupted', flush=True)
    """)
    process = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)
    try:
        pids = [int(pid) for pid in process.stdout.readline().split()]
        assert len(pids) == 2, process.stderr.read()
        time.sleep(1.0)   # the workers are stepping
        os.killpg(process.pid, signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert 'interrupted' in out and process.returncode == 0, err
    assert 'Process uav-ipp-missions' not in err and 'Traceback' not in err, err
    for pid in pids:
        assert not os.path.exists(f'/proc/{pid}') or 'zombie' in open(f'/proc/{pid}/status').read()
