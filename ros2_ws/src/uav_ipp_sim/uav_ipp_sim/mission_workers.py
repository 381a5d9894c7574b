"""Batched missions stepped by worker processes, one per core: what `BatchedMissions` does, on every core.

numba's threads share one step's kernels between the cores (`bench_env`: 1.37x on 2 at E = 64), but the noise draws,
the increment tables, the masks and the Python between kernels stay on one. A worker process per core runs
every part of a step for its own missions at once. `MissionWorkers` starts W processes; each holds a slice
of every world it serves (contiguous missions, one `BatchedMissions` per slice, 1 numba thread), and
`MissionWorkers.world(i)` is world i's stepping and observation surface: `reset`, `step`, `action_masks`,
`actor_observations`, `critic_state`, `encoder_inputs`, `interest_entropy`, `interest_totals`, and what
`evaluation.run_missions` records: `all_metrics`, `lattice_nodes`. Every call goes
to the workers holding a slice of that world at once and their answers are joined in mission order. The
observations of every step (actor planes, critic state, masks: ~1.6 MB at 64 missions; and the ADR encoder's
inputs at the size a world is built for: ~2 MB more at 30 missions) are written by the workers into a
memory-mapped buffer per world instead of being pickled through the pipes (~2 ms per MB here); the buffers'
files are unlinked once every worker has mapped them, so nothing is left behind however the processes end.

Each world learns what its caller asks between two steps (and after a reset) and sends that list with the next
`step` (or `reset`): the workers compute those observations right after stepping, so the calls that follow are
answered from what came back with the step, without another round trip through the pipes. One wait per step
instead of one per call: every wait lasts as long as the slower worker, so fewer waits give the cores more of
the step (`bench_env`'s worker figure). Only calls that read the missions are prepared (`PREPARED_METHODS`; encoder
inputs only at the size the area grid is kept at), one set of arguments per buffered method; any other call, or
the same one with other arguments, is asked as before.
After a step that ends every mission nothing is prepared, since a reset comes next. `step_worlds` (and
`reset_worlds`) step several worlds of a pool (training's one per scenario) with one wait for all of them: every
world's step is sent before any answer is read, and each worker steps its slices one after another.

A mission's results do not depend on the batch it flies in, the slot or the thread count, so a world
stepped by any number of workers gives the same arrays as one `BatchedMissions` of all its missions, bit
for bit (uav_ipp_sim/test/test_mission_workers.py). Workers are started with 'spawn' (a fork of a process
that runs torch or numba threads can deadlock), exit when their pipe closes (so they end with the process
that started them, however it ends), leave Ctrl-C to that process, and a worker that dies or fails turns into a
`WorkerError` naming it.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import tempfile
import traceback
import weakref
from typing import Sequence

import numpy as np

from uav_ipp_agent.features import ACTOR_PLANES, CRITIC_PLANES, MAP_CHANNELS, PlanningGrid
from uav_ipp_agent.lattice import N_ACTIONS
from uav_ipp_agent.mission import MissionConfig

from .batched_world import StepResult


class WorkerError(RuntimeError):
    """A mission worker process died or raised."""


# Calls that only read the missions, so a worker may answer them right after a step (module doc).
PREPARED_METHODS = frozenset({'action_masks', 'actor_observations', 'critic_state', 'encoder_inputs',
                              'interest_entropy', 'interest_totals', 'lattice_nodes', 'all_metrics'})


def output_shapes(config: MissionConfig, n_envs: int,
                  encoder_size: int = 0) -> dict[str, tuple[tuple[int, ...], type]]:
    """Shape and dtype of the per-step observations a world's buffer holds, by method name (with the encoder
    inputs `BatchedMissions.encoder_inputs(encoder_size)` when encoder_size > 0)."""
    grid = PlanningGrid(config).shape
    n = config.n_agents
    shapes = {'actor_observations': ((n_envs, n, len(ACTOR_PLANES), *grid), np.float32),
              'critic_state': ((n_envs, len(CRITIC_PLANES), *grid), np.float32),
              'action_masks': ((n_envs, n, N_ACTIONS), np.bool_)}
    if encoder_size:
        shapes['encoder_inputs'] = ((n_envs, n, len(MAP_CHANNELS), encoder_size, encoder_size), np.float32)
    return shapes


def _map_outputs(path: str, config: MissionConfig, n_envs: int, encoder_size: int,
                 mode: str) -> dict[str, np.ndarray]:
    """Views, by method, into one world's observation buffer file (laid out in output_shapes' order)."""
    views, offset = {}, 0
    for method, (shape, dtype) in output_shapes(config, n_envs, encoder_size).items():
        views[method] = np.memmap(path, dtype=dtype, mode=mode, offset=offset, shape=shape)
        offset += int(np.prod(shape)) * np.dtype(dtype).itemsize
    return views


def _buffer_bytes(config: MissionConfig, n_envs: int, encoder_size: int) -> int:
    shapes = output_shapes(config, n_envs, encoder_size).values()
    return sum(int(np.prod(shape)) * np.dtype(dtype).itemsize for shape, dtype in shapes)


def one_thread_per_process() -> None:
    """A mission worker's threads: 1 numba thread (the other cores run the other workers) and 1 OpenMP thread
    for a torch imported after this (an actor policy flown in a worker)."""
    import numba
    os.environ['OMP_NUM_THREADS'] = '1'
    numba.set_num_threads(1)


def _serve(conn, worlds: Sequence[tuple[MissionConfig, int, int, int, int, str]]) -> None:
    """Worker loop: hold one BatchedMissions per world slice (config, world's missions, encoder size, first,
    count, buffer) and answer (world, method, args); observations of the buffer's shapes go into the world's
    buffer (answered None), the rest back through the pipe."""
    from .batched_world import BatchedMissions
    # Ctrl-C at the terminal reaches the whole process group; it is the parent's to handle: it closes the pool
    # and the workers end on its None or on the closed pipe, instead of each dying with a traceback mid-step.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    one_thread_per_process()
    missions, outputs = [], []
    for config, n_world, encoder_size, first, n, path in worlds:
        missions.append(BatchedMissions(config, n) if n else None)
        views = _map_outputs(path, config, n_world, encoder_size, 'r+') if n else {}
        outputs.append({method: view[first:first + n] for method, view in views.items()})
    conn.send(('ready', None))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):   # the process that started us is gone
            return
        if request is None:
            return
        world, method, args, prepare = request
        try:
            result = _answer(missions[world], outputs[world], method, args)
            if prepare is not None:   # a step or a reset: the calls that will follow it, answered now
                ended = method == 'step' and bool(np.all(result.terminated))
                result = (result, [] if ended else [_prepared(missions[world], outputs[world], *call)
                                                    for call in prepare])
            conn.send(('ok', result))
        except Exception:   # noqa: BLE001 - sent back and raised there as a WorkerError
            conn.send(('error', traceback.format_exc()))


def _answer(missions, outputs: dict, method: str, args: tuple):
    """`missions.method(*args)`; an observation of its buffer's shape goes into the buffer (answered None)."""
    result = getattr(missions, method)(*args)
    view = outputs.get(method)
    if view is not None and view.shape == result.shape:   # encoder inputs of another size: the pipe
        view[...] = result
        return None
    return result


def _prepared(missions, outputs: dict, method: str, args: tuple) -> tuple[bool, object]:
    """(True, answer) of a prepared call, or (False, None) if it failed (asked again, it raises there) or would
    change the missions: encoder inputs of another size than the kept one switch the area grid, which only the
    caller's own call may do."""
    if method == 'encoder_inputs' and missions.encoder_input_size != args[0]:
        return False, None
    try:
        return True, _answer(missions, outputs, method, args)
    except Exception:   # noqa: BLE001 - the caller's own call of it reports the error
        return False, None


class MissionWorkers:
    """W worker processes holding, for each world (config, n_envs[, encoder_size]), a contiguous slice of its
    missions. A world's encoder_size (default 0: none) is the ADR input size whose `encoder_inputs` come back
    through the shared buffer; other sizes are served too, through the pipes."""

    def __init__(self, worlds: Sequence[tuple], workers: int, start_timeout: float = 120.0):
        if workers < 1:
            raise ValueError(f'workers must be >= 1, got {workers}')
        worlds = [(world[0], int(world[1]), int(world[2]) if len(world) > 2 else 0) for world in worlds]
        if not worlds or any(n < 1 for _, n, _ in worlds):
            raise ValueError('MissionWorkers needs at least one world of at least one mission')
        if any(size < 0 for _, _, size in worlds):
            raise ValueError('an encoder input size must be >= 0')
        self.workers = workers
        self.round_trips = 0   # calls sent to the workers (each waits for the slowest one asked)
        # slices[i][w] = the missions of world i that worker w holds (empty for a world smaller than the pool)
        self.slices = [np.array_split(np.arange(n), workers) for _, n, _ in worlds]
        shm = '/dev/shm' if os.path.isdir('/dev/shm') else None
        paths = []
        for config, n, size in worlds:
            fd, path = tempfile.mkstemp(prefix='uav-ipp-missions-', dir=shm)
            os.ftruncate(fd, _buffer_bytes(config, n, size))
            os.close(fd)
            paths.append(path)
        self._worlds = [WorkerWorld(self, i, config, n, _map_outputs(paths[i], config, n, size, 'r'))
                        for i, (config, n, size) in enumerate(worlds)]
        context = multiprocessing.get_context('spawn')
        self._conns, self._processes = [], []
        self._finalizer = weakref.finalize(self, _shutdown, self._conns, self._processes, paths)
        for w in range(workers):
            parent, child = context.Pipe()
            held = [(config, n, size, int(self.slices[i][w][0]) if len(self.slices[i][w]) else 0,
                     len(self.slices[i][w]), paths[i]) for i, (config, n, size) in enumerate(worlds)]
            process = context.Process(target=_serve, name=f'uav-ipp-missions-{w}', daemon=True, args=(child, held))
            process.start()
            child.close()
            self._conns.append(parent)
            self._processes.append(process)
        try:
            for w, conn in enumerate(self._conns):
                if not conn.poll(start_timeout):
                    raise WorkerError(f'mission worker {w} did not start within {start_timeout:.0f} s')
                self._receive(w)
        except WorkerError:
            self.close()
            raise
        _unlink(paths)   # every worker has mapped the buffers: the mappings outlive the names

    def world(self, index: int) -> 'WorkerWorld':
        return self._worlds[index]

    def call(self, world: int, method: str, per_worker_args: Sequence[tuple],
             prepare: Sequence[Sequence[tuple]] | None = None) -> list:
        """Send `method` with each worker's args to the workers holding part of `world`; their answers.

        With `prepare` (per worker, a list of (method, args)), each answer is (answer, [(ok, prepared answer)]):
        the worker also answered those calls right after this one (module doc).
        Every asked worker's answer is read before an error is raised, so a call that fails in a worker
        leaves the pool usable; a worker that died closes the pool (its missions are lost)."""
        return self.answers(self.send(world, method, per_worker_args, prepare))

    def send(self, world: int, method: str, per_worker_args: Sequence[tuple],
             prepare: Sequence[Sequence[tuple]] | None = None) -> list[int]:
        """`call` without waiting: the workers asked, whose answers `answers` reads. Calls sent to one worker
        are answered in the order they were sent, so several worlds' calls can be sent before any answer."""
        if not self._finalizer.alive:
            raise WorkerError('the mission workers are closed')
        self.round_trips += 1
        holders = [w for w in range(self.workers) if len(self.slices[world][w])]
        for i, (w, args) in enumerate(zip(holders, per_worker_args)):
            try:
                self._conns[w].send((world, method, args, None if prepare is None else prepare[i]))
            except (BrokenPipeError, OSError) as error:
                self.close()
                raise WorkerError(f'mission worker {w} is gone ({error}); the pool is closed') from None
        return holders

    def answers(self, holders: Sequence[int]) -> list:
        """The answers of `holders` to the oldest call sent to them and not read yet (see `call`)."""
        answers, failures = [], []
        for w in holders:
            try:
                answers.append(self._receive(w))
            except WorkerError as error:
                failures.append(error)
        if failures:
            raise failures[0]
        return answers

    def _receive(self, w: int):
        try:
            status, value = self._conns[w].recv()
        except (EOFError, OSError):
            code = self._processes[w].exitcode
            self.close()
            raise WorkerError(f'mission worker {w} died (exit code {code}); the pool is closed') from None
        if status == 'error':
            raise WorkerError(f'mission worker {w} failed:\n{value}')
        return value

    def close(self) -> None:
        """Stop the workers (also at garbage collection and interpreter exit)."""
        self._finalizer()

    def __enter__(self) -> 'MissionWorkers':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _unlink(paths) -> None:
    for path in paths:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


def _shutdown(conns, processes, paths) -> None:
    _unlink(paths)
    for conn in conns:
        try:
            conn.send(None)
        except (BrokenPipeError, OSError):
            pass
    for process in processes:
        process.join(timeout=10)
        if process.is_alive():
            process.terminate()
            process.join(timeout=5)
    for conn in conns:
        conn.close()


class WorkerWorld:
    """One world of a MissionWorkers pool: BatchedMissions' stepping and observation calls over its workers."""

    def __init__(self, pool: MissionWorkers, index: int, config: MissionConfig, n_envs: int,
                 outputs: dict[str, np.ndarray]):
        self._pool, self._index, self._outputs = pool, index, outputs
        self.config, self.n_envs = config, n_envs
        self.n_agents, self.budget = config.n_agents, config.budget
        self.grid = PlanningGrid(config)
        # the calls asked after the last reset / step (learned), those asked since the last stepping call,
        # what that call was ('reset', 'step', or 'ended' after a step that ended every mission), and the
        # answers the workers prepared with it, by (method, per-worker args)
        self._after: dict[str, list] = {'reset': [], 'step': []}
        self._asked: list = []
        self._since = 'ended'
        self._ready: dict[tuple, list] = {}

    def _parts(self) -> list[np.ndarray]:
        return [part for part in self._pool.slices[self._index] if len(part)]

    def _ask(self, method: str, per_worker_args: list) -> list:
        """A call that reads the missions: its prepared answers if the last step brought them, else asked now."""
        args = tuple(tuple(a) for a in per_worker_args)
        key = (method, args)
        if method in PREPARED_METHODS and key not in self._asked and (
                method not in self._outputs or all(name != method for name, _ in self._asked)):
            self._asked.append(key)   # one set of arguments per buffered method: the buffer holds one
        if key in self._ready:
            return self._ready[key]
        if method in self._outputs:   # the buffer is overwritten: what was prepared in it is gone
            self._ready = {k: v for k, v in self._ready.items() if k[0] != method}
        return self._pool.call(self._index, method, per_worker_args)

    def reset(self, seeds, envs=None) -> None:
        """Start new missions with `seeds` in every mission (`envs` other than all is not served)."""
        if envs is not None and not np.array_equal(np.atleast_1d(envs), np.arange(self.n_envs)):
            raise ValueError('WorkerWorld.reset resets every mission of the world')
        self._finish(self._begin('reset', seeds))

    def step(self, actions) -> StepResult:
        """One team step of every mission with actions (E, N)."""
        return self._finish(self._begin('step', actions))

    def _begin(self, method: str, values) -> tuple:
        """Send a reset (seeds) or a step (actions) without waiting, with the calls asked after the last one of
        its kind (module doc); `_finish` reads the answers."""
        if method == 'reset':
            values = np.broadcast_to(np.asarray(values, dtype=np.int64), (self.n_envs,))
        else:
            values = np.asarray(values, dtype=np.int64).reshape(self.n_envs, self.n_agents)
        per_worker_args = [(values[part],) for part in self._parts()]
        if self._since != 'ended':
            self._after[self._since] = self._asked
        self._asked, self._ready, self._since = [], {}, 'ended'
        calls = self._after[method]
        prepare = [[(name, args[w]) for name, args in calls] for w in range(len(per_worker_args))]
        return method, calls, self._pool.send(self._index, method, per_worker_args, prepare=prepare)

    def _finish(self, started: tuple) -> StepResult | None:
        """The answers of `_begin`'s call; what the workers prepared with it is kept for the calls that follow."""
        method, calls, holders = started
        answers = self._pool.answers(holders)
        results = [answer[0] for answer in answers]
        prepared = [answer[1] for answer in answers]
        if all(len(p) == len(calls) for p in prepared):   # empty after a step that ended the missions
            for c, (name, args) in enumerate(calls):
                if all(p[c][0] for p in prepared):
                    self._ready[(name, args)] = [p[c][1] for p in prepared]
        if method == 'reset':
            self._since = 'reset'
            return None
        self._since = 'ended' if all(np.all(r.terminated) for r in results) else 'step'
        return StepResult(*(np.concatenate([getattr(r, name) for r in results])
                            for name in ('rewards', 'terminated', 'executed_actions', 'entropy_reduction')))

    def _joined(self, method: str, *args) -> np.ndarray:
        answers = self._ask(method, [args] * len(self._parts()))
        if answers[0] is None:   # written into the buffer; a copy, as BatchedMissions returns new arrays
            return np.array(self._outputs[method])
        return np.concatenate(answers)

    def action_masks(self) -> np.ndarray:
        return self._joined('action_masks')

    def actor_observations(self, lookahead: bool = True) -> np.ndarray:
        return self._joined('actor_observations', bool(lookahead))

    def critic_state(self) -> np.ndarray:
        return self._joined('critic_state')

    def encoder_inputs(self, size: int) -> np.ndarray:
        return self._joined('encoder_inputs', int(size))

    def interest_entropy(self) -> np.ndarray:
        return self._joined('interest_entropy')

    def interest_totals(self) -> np.ndarray:
        return self._joined('interest_totals')

    def lattice_nodes(self) -> np.ndarray:
        return self._joined('lattice_nodes')

    def all_metrics(self, envs=None) -> dict[str, np.ndarray]:
        """`BatchedMissions.all_metrics` of missions `envs` (ascending; default all), each on its worker."""
        envs = np.arange(self.n_envs) if envs is None else np.asarray(envs, dtype=np.int64)
        parts = self._parts()
        local = [(envs[np.isin(envs, part)] - part[0]).tolist() for part in parts]
        answers = [a for a in self._ask('all_metrics', [(tuple(ids),) for ids in local]) if a]
        return {name: np.concatenate([a[name] for a in answers]) for name in (answers[0] if answers else ())}


def step_worlds(worlds: Sequence, actions: Sequence[np.ndarray]) -> list[StepResult]:
    """`world.step(actions[i])` of every world, in order: BatchedMissions step in this process; the steps of
    WorkerWorlds are all sent before any answer is read, so the workers step one world after another without
    waiting for this process in between (one wait for all of them, not one per world)."""
    return _all_worlds(worlds, 'step', actions)


def reset_worlds(worlds: Sequence, seeds: Sequence[np.ndarray]) -> None:
    """`world.reset(seeds[i])` of every world, as `step_worlds` steps them."""
    _all_worlds(worlds, 'reset', seeds)


def _all_worlds(worlds: Sequence, method: str, values: Sequence) -> list:
    """Every WorkerWorld's call sent, then every world's answer read in order. Every sent call is read even
    after a failure (the first is raised at the end), so that the pipes stay in step."""
    started, failure = {}, None
    for i, (world, v) in enumerate(zip(worlds, values)):
        if isinstance(world, WorkerWorld):
            try:
                started[i] = world._begin(method, v)
            except Exception as error:   # noqa: BLE001 - raised below, once the sent calls are read
                failure = error
                break
    results = []
    for i, (world, v) in enumerate(zip(worlds, values)):
        try:
            if i in started:
                results.append(world._finish(started[i]))
            elif failure is None:
                results.append(getattr(world, method)(v))
        except Exception as error:   # noqa: BLE001 - raised below, once the sent calls are read
            failure = failure or error
    if failure is not None:
        raise failure
    return results
