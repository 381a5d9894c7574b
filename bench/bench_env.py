"""Benchmark the in-process missions: team-steps/s single and batched, per-part split, memory per env.

A team step is what training does per step of E missions: random masked actions, `step` (moves,
measurements, belief updates of every agent map and the global map, reward), the actor observations
(E, N, 13, 11, 11) and the critic state (E, 5, 11, 11). Missions run the mission YAML's defaults
(4 UAVs, 493 x 493 maps, budget 14). Every configuration runs with 1 and with 2 numba threads in the
same process (`numba.set_num_threads`) and with 2 worker processes of 1 thread each
(`uav_ipp_sim.mission_workers`, every part of a step on every core), in alternating episodes on the same
missions, so the columns see the same machine load. The machine is shared: each figure is the fastest of its episodes
(the least disturbed one), with the median beside it; CPU seconds of the process are reported too.

Figures per (threads or workers, E):
- team-steps/s in steady state (steps only) and per episode including `reset` (terrain, start poses,
  first measurement: what a training loop sees, and what the reference's 7.4 team-steps/s includes),
  and team steps per CPU-second of the process;
- the split of the steady-state time per team step: sensor (noise draws + classification), map update
  (the belief kernel), features (actor observations + critic state), other (moves, masks, comms,
  increments, Python); with workers the parts run in the worker processes and only features (the
  observation calls, with their transfer) and the total are timed;
- memory per env of the batched form: bytes of its arrays, and the RSS growth of building + running it.

`--independent N` (default 2) also runs the E missions as N independent processes of E / N missions, 1 numba
thread each, that share nothing and are started together each episode: what N cores of this machine give for
this work with no coordination at all, the ceiling for any way of stepping missions in parallel. At E = 64 the
figure per process (32 missions each) is printed beside the 2,500 each would need for issue 15's 5,000 on 2 cores.

    source scripts/env.sh && python bench/bench_env.py            # default, ~1-2 minutes
    python bench/bench_env.py --envs 1 16 32 64 128 --episodes 8      # more

Prints a table and writes bench-results/env.json (with CPU count and library versions).
"""

from __future__ import annotations

import argparse
import gc
import math
import multiprocessing
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'bench'))
for package in ('uav_ipp_agent', 'uav_ipp_sim', 'uav_ipp_train'):
    sys.path.insert(0, str(REPO / 'ros2_ws' / 'src' / package))

import numba  # noqa: E402
import numpy as np  # noqa: E402
from benchlib import write_report  # noqa: E402

from uav_ipp_agent.mission import load_mission  # noqa: E402
from uav_ipp_sim.batched_world import BatchedMissions  # noqa: E402
from uav_ipp_sim.mission_workers import MissionWorkers  # noqa: E402

# The IROS 2023 reference code on this machine (docs/mission-parameters.md, "Reference speed").
REFERENCE_TEAM_STEPS_PER_S = 7.4            # with ground-truth generation
REFERENCE_TEAM_STEPS_PER_S_NO_TRUTH = 8.7   # without
TARGET_BATCHED_TEAM_STEPS_PER_S = 2000.0     # issue 3
TARGET_TWO_CORES_TEAM_STEPS_PER_S = 5000.0   # issue 15, E = 64 on 2 cores
PARTS = ('sensor', 'map_update', 'features', 'other')


def rss_bytes() -> int:
    with open('/proc/self/status') as f:
        return next(int(line.split()[1]) for line in f if line.startswith('VmRSS:')) * 1024


class PartTimer:
    """Wraps bound methods of one BatchedMissions instance to accumulate their wall time per part."""

    def __init__(self, missions: BatchedMissions):
        self.seconds = dict.fromkeys(PARTS[:-1], 0.0)
        self.enabled = False
        self._wrap(missions.sensor, 'noise', 'sensor')
        self._wrap(missions.sensor, 'classify', 'sensor')
        self._wrap(missions.stack, 'apply', 'map_update')

    def _wrap(self, owner, name: str, part: str):
        method = getattr(owner, name)

        def timed(*args, **kwargs):
            if not self.enabled:
                return method(*args, **kwargs)
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - start

        setattr(owner, name, timed)  # an instance attribute shadows the method

    def reset(self):
        self.seconds = dict.fromkeys(self.seconds, 0.0)


def threading_layer() -> str:
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel kernel has run
        return 'none'


def random_masked_actions(masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(E, N) uniformly random allowed actions (vectorized: argmax of masked uniform draws)."""
    return np.argmax(rng.random(masks.shape) * masks, axis=-1)


def run_episode(missions, timer: PartTimer | None, seeds: np.ndarray, rng) -> dict:
    """One timed episode of every mission: reset, then `budget` team steps with observations.

    `missions` is a BatchedMissions (with its PartTimer) or a MissionWorkers world (timer None: its parts run
    in the workers, so only the total and the features call are timed here)."""
    budget = missions.budget
    start = time.perf_counter()
    missions.reset(seeds)
    reset_seconds = time.perf_counter() - start
    if timer is not None:
        timer.reset()
        timer.enabled = True
    policy = features = 0.0
    cpu_start = time.process_time()
    wall_start = time.perf_counter()
    for _ in range(budget):
        t0 = time.perf_counter()
        actions = random_masked_actions(missions.action_masks(), rng)
        t1 = time.perf_counter()
        missions.step(actions)
        t2 = time.perf_counter()
        missions.actor_observations()
        missions.critic_state()
        features += time.perf_counter() - t2
        policy += t1 - t0
    steps_seconds = time.perf_counter() - wall_start
    cpu_seconds = time.process_time() - cpu_start
    if timer is None:
        parts = dict.fromkeys(PARTS[:-1], float('nan'))
    else:
        timer.enabled = False
        parts = dict(timer.seconds)
    parts['features'] = features
    parts['other'] = steps_seconds - sum(v for v in parts.values() if not math.isnan(v))
    return {'steps_s': steps_seconds, 'reset_s': reset_seconds, 'cpu_s': cpu_seconds, 'policy_s': policy,
            'parts_s': parts}


def _independent_process(conn, config, seeds) -> None:
    """Spawned: its own BatchedMissions of len(seeds) missions on 1 numba thread; each seed offset received on
    `conn` runs one episode of random masked actions and sends back its run_episode figures (None ends it)."""
    numba.set_num_threads(1)
    missions = BatchedMissions(config, len(seeds))
    rng = np.random.default_rng(int(seeds[0]))
    run_episode(missions, None, seeds, rng)   # warm-up: first touch of every page
    conn.send('ready')
    while True:
        offset = conn.recv()
        if offset is None:
            break
        conn.send(run_episode(missions, None, seeds + offset, rng))


class IndependentProcesses:
    """N processes, each stepping its own share of the E missions, sharing nothing (see module doc)."""

    def __init__(self, config, seeds: np.ndarray, n: int):
        context = multiprocessing.get_context('spawn')
        self.conns, self.processes = [], []
        for share in np.array_split(seeds, n):
            parent, child = context.Pipe()
            process = context.Process(target=_independent_process, args=(child, config, share),
                                      daemon=True)
            process.start()
            child.close()
            self.conns.append(parent)
            self.processes.append(process)
        for conn in self.conns:
            if conn.recv() != 'ready':
                raise RuntimeError('an independent process did not start')

    def run_episode(self, offset: int) -> dict:
        """One episode in every process at once: the slowest one's wall time is the episode's."""
        for conn in self.conns:
            conn.send(int(offset))
        samples = [conn.recv() for conn in self.conns]
        slowest = max(samples, key=lambda sample: sample['steps_s'])
        return {'steps_s': slowest['steps_s'], 'reset_s': max(sample['reset_s'] for sample in samples),
                'cpu_s': sum(sample['cpu_s'] for sample in samples), 'policy_s': slowest['policy_s'],
                'parts_s': dict.fromkeys(PARTS, float('nan'))}

    def close(self) -> None:
        for conn in self.conns:
            conn.send(None)
        for process in self.processes:
            process.join(timeout=30)
            if process.is_alive():
                process.kill()


def summarize(n_envs: int, budget: int, samples: list[dict]) -> dict:
    """Figures of one (threads, E) from its episodes: the fastest episode (least disturbed by other
    load on the machine) and the median one."""
    team_steps = n_envs * budget
    best = min(samples, key=lambda sample: sample['steps_s'])
    median_steps = float(np.median([sample['steps_s'] for sample in samples]))
    median_reset = float(np.median([sample['reset_s'] for sample in samples]))
    return {
        'n_envs': n_envs, 'episodes': len(samples), 'team_steps_per_episode': team_steps,
        'team_steps_per_s': team_steps / best['steps_s'],
        'team_steps_per_s_median': team_steps / median_steps,
        'team_steps_per_s_with_reset': team_steps / (best['steps_s'] + best['reset_s']),
        'team_steps_per_s_with_reset_median': team_steps / (median_steps + median_reset),
        # CPU time of the process (all threads) per team step: with one thread, the contention-proof cost
        'team_steps_per_cpu_s': team_steps / best['cpu_s'],
        'cpu_us_per_team_step': 1e6 * best['cpu_s'] / team_steps,
        'reset_ms_per_env': 1e3 * best['reset_s'] / n_envs,
        'policy_us_per_team_step': 1e6 * best['policy_s'] / team_steps,
        'us_per_team_step': {part: 1e6 * seconds / team_steps for part, seconds in best['parts_s'].items()},
        'share': {part: seconds / best['steps_s'] for part, seconds in best['parts_s'].items()},
    }


def run_batch_size(config, n_envs: int, thread_counts, worker_counts, episodes: int, seed: int,
                   independent: int = 0) -> list[dict]:
    """Every thread count (one process), every worker count (`MissionWorkers`, 1 numba thread each) and
    `independent` processes (module doc) on the same E missions, in alternating episodes so that the machine's
    load affects them alike; plus the memory of the batched form."""
    gc.collect()
    rss_before = rss_bytes()
    missions = BatchedMissions(config, n_envs)
    timer = PartTimer(missions)
    rng = np.random.default_rng(seed)
    seeds = seed * 100_000 + np.arange(n_envs)
    for threads in thread_counts:  # warm-up: first touch of every page, dispatch of every build
        numba.set_num_threads(threads)
        run_episode(missions, timer, seeds, rng)
    rss_after = rss_bytes()
    array_bytes = missions.mission_nbytes
    pools = {w: MissionWorkers([(config, n_envs)], w) for w in worker_counts if w <= n_envs}
    for pool in pools.values():
        run_episode(pool.world(0), None, seeds, rng)
    alone = IndependentProcesses(config, seeds, independent) if 2 <= independent <= n_envs else None
    runs = [('threads', threads) for threads in thread_counts] + [('workers', w) for w in pools]
    runs += [('independent', independent)] if alone is not None else []
    samples = {run: [] for run in runs}
    try:
        for episode in range(episodes):
            episode_seeds = seeds + (episode + 1) * n_envs
            for run in runs:
                kind, count = run
                if kind == 'threads':
                    numba.set_num_threads(count)
                    samples[run].append(run_episode(missions, timer, episode_seeds, rng))
                elif kind == 'workers':
                    samples[run].append(run_episode(pools[count].world(0), None, episode_seeds, rng))
                else:
                    samples[run].append(alone.run_episode((episode + 1) * n_envs))
    finally:
        for pool in pools.values():
            pool.close()
        if alone is not None:
            alone.close()
    results = []
    modes = {'threads': 'in_process', 'workers': 'worker_processes', 'independent': 'independent_processes'}
    for kind, count in runs:
        figures = summarize(n_envs, config.budget, samples[(kind, count)])
        figures.update(mode=modes[kind], numba_threads=count if kind == 'threads' else 1,
                       workers=count if kind == 'workers' else 0,
                       independent_processes=count if kind == 'independent' else 0,
                       array_bytes_per_env=array_bytes / n_envs,
                       rss_delta_bytes_per_env=(rss_after - rss_before) / n_envs)
        if kind != 'threads':   # the work runs in other processes: this process's CPU time says nothing
            figures.update(team_steps_per_cpu_s=None, cpu_us_per_team_step=None)
        results.append(figures)
    del missions, timer
    gc.collect()
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--envs', type=int, nargs='+', default=[1, 16, 64], help='batch sizes E')
    parser.add_argument('--episodes', type=int, default=4,
                        help='timed episodes per configuration (more for small E)')
    parser.add_argument('--threads', type=int, nargs='+', default=[1, 2], help='numba thread counts (one process)')
    parser.add_argument('--workers', type=int, nargs='*', default=[2],
                        help='worker process counts (MissionWorkers, 1 numba thread each); none to skip')
    parser.add_argument('--independent', type=int, default=2,
                        help='also run that many independent processes sharing nothing (the machine\'s ceiling '
                             'for stepping missions in parallel, module doc); 0 to skip')
    parser.add_argument('--seed', type=int, default=1)
    args = parser.parse_args(argv)
    if max(args.threads) > numba.config.NUMBA_NUM_THREADS:
        parser.error(f'--threads {max(args.threads)} > NUMBA_NUM_THREADS={numba.config.NUMBA_NUM_THREADS}')
    config = load_mission()
    print(f'bench_env: {config.n_agents} UAVs, {config.grid_size}x{config.grid_size} maps, budget {config.budget}; '
          f'E = {args.envs}, numba threads {args.threads}, worker processes {args.workers}, {args.episodes} timed '
          'episodes each')
    BatchedMissions(config, 1).reset([0])  # compile / load every kernel before timing anything

    def label(r: dict) -> str:
        if r['independent_processes']:
            return f'{r["independent_processes"]} alone'
        return f'{r["workers"]} workers' if r['workers'] else f'{r["numba_threads"]} thread' + (
            's' if r['numba_threads'] > 1 else '')

    def us(value) -> str:
        return '-' if math.isnan(value) else f'{value:.0f}'

    results = []
    for n_envs in args.envs:
        # small batches: more episodes, so that every figure rests on >= ~400 team steps
        episodes = max(args.episodes, -(-400 // (n_envs * config.budget)))
        for figures in run_batch_size(config, n_envs, args.threads, args.workers, episodes, args.seed,
                                      args.independent):
            results.append(figures)
            split = ' '.join(f'{part} {us(figures["us_per_team_step"][part]):>5}' for part in PARTS)
            per_cpu = figures['team_steps_per_cpu_s']
            print(f'  {label(figures):>10} E {n_envs:4d}: {figures["team_steps_per_s"]:8.1f} '
                  f'team-steps/s (median {figures["team_steps_per_s_median"]:7.1f}, with reset '
                  f'{figures["team_steps_per_s_with_reset"]:7.1f}, '
                  f'{"-" if per_cpu is None else f"{per_cpu:.1f}"} per CPU-s) | us/team-step: {split}')

    best = max((r for r in results if r['n_envs'] > 1 and not r['independent_processes']),
               key=lambda r: r['team_steps_per_s'], default=None)
    print()
    print('| run | E | team-steps/s | with reset | per CPU-s | x reference (7.4) | sensor us | '
          'map update us | features us | other us | array MiB/env | RSS MiB/env |')
    print('|---|---|---|---|---|---|---|---|---|---|---|---|')
    for r in results:
        part = r['us_per_team_step']
        per_cpu = '-' if r['team_steps_per_cpu_s'] is None else f'{r["team_steps_per_cpu_s"]:.0f}'
        print(f'| {label(r)} | {r["n_envs"]} | {r["team_steps_per_s"]:.0f} | '
              f'{r["team_steps_per_s_with_reset"]:.0f} | {per_cpu} | '
              f'{r["team_steps_per_s_with_reset"] / REFERENCE_TEAM_STEPS_PER_S:.0f} | '
              f'{us(part["sensor"])} | {us(part["map_update"])} | {us(part["features"])} | {us(part["other"])} | '
              f'{r["array_bytes_per_env"] / 2**20:.1f} | {r["rss_delta_bytes_per_env"] / 2**20:.1f} |')
    verdict = {}
    if best is not None:
        met = best['team_steps_per_s'] >= TARGET_BATCHED_TEAM_STEPS_PER_S
        met_with_reset = best['team_steps_per_s_with_reset'] >= TARGET_BATCHED_TEAM_STEPS_PER_S
        verdict = {'best_batched': {k: best[k] for k in ('mode', 'numba_threads', 'workers', 'n_envs',
                                                         'team_steps_per_s', 'team_steps_per_s_with_reset')},
                   'target_team_steps_per_s': TARGET_BATCHED_TEAM_STEPS_PER_S,
                   'target_met_steady_state': met, 'target_met_with_reset': met_with_reset}
        at_64 = {(r['mode'], r['workers'] or r['independent_processes'] or r['numba_threads']): r
                 for r in results if r['n_envs'] == 64}
        if ('worker_processes', 2) in at_64:   # issue 15: both cores, >= 5,000 team-steps/s at E = 64
            r = at_64[('worker_processes', 2)]
            verdict['two_workers_at_64'] = {'team_steps_per_s': r['team_steps_per_s'],
                                            'target': TARGET_TWO_CORES_TEAM_STEPS_PER_S,
                                            'met': r['team_steps_per_s'] >= TARGET_TWO_CORES_TEAM_STEPS_PER_S}
        if ('independent_processes', 2) in at_64 and ('in_process', 1) in at_64:
            one = at_64[('in_process', 1)]['team_steps_per_s']
            alone = at_64[('independent_processes', 2)]['team_steps_per_s']
            verdict['two_core_ceiling_at_64'] = {
                'one_thread_team_steps_per_s': one, 'two_independent_processes_team_steps_per_s': alone,
                'two_independent_processes_x_one_thread': alone / one,
                'per_process_of_32_missions_team_steps_per_s': alone / 2,
                'per_process_the_target_needs': TARGET_TWO_CORES_TEAM_STEPS_PER_S / 2}
        print(f'\nbest batched: {best["team_steps_per_s"]:.0f} team-steps/s steady state '
              f'({best["team_steps_per_s_with_reset"]:.0f} with reset) at E={best["n_envs"]}, {label(best)}: '
              f'target {TARGET_BATCHED_TEAM_STEPS_PER_S:.0f} '
              f'{"MET" if met else "NOT met"} (with reset: {"met" if met_with_reset else "not met"}); '
              f'{best["team_steps_per_s_with_reset"] / REFERENCE_TEAM_STEPS_PER_S:.0f}x the reference code\'s '
              f'{REFERENCE_TEAM_STEPS_PER_S} team-steps/s')
        for_one = {r['mode'] + str(r['workers'] or r['independent_processes'] or r['numba_threads']):
                   r['team_steps_per_s'] for r in results if r['n_envs'] == best['n_envs']}
        if 'in_process1' in for_one:
            print('same E, same run, x 1 thread: ' + ', '.join(f'{k} {v / for_one["in_process1"]:.2f}x'
                                                              for k, v in for_one.items()))
        if 'two_core_ceiling_at_64' in verdict:
            c = verdict['two_core_ceiling_at_64']
            print(f'issue 15 at E=64: two independent processes of 32 missions make '
                  f'{c["two_independent_processes_team_steps_per_s"]:.0f} team-steps/s '
                  f'({c["two_independent_processes_x_one_thread"]:.2f}x one thread of 64), '
                  f'{c["per_process_of_32_missions_team_steps_per_s"]:.0f} each; '
                  f'{TARGET_TWO_CORES_TEAM_STEPS_PER_S:.0f} on 2 cores needs '
                  f'{c["per_process_the_target_needs"]:.0f} from each')
    write_report('env', {
        'config': {'n_agents': config.n_agents, 'grid_size': config.grid_size, 'budget': config.budget,
                   'comm_range': config.comms.range},
        'results': results, 'verdict': verdict,
        'reference_team_steps_per_s': REFERENCE_TEAM_STEPS_PER_S,
        'reference_team_steps_per_s_without_truth': REFERENCE_TEAM_STEPS_PER_S_NO_TRUTH,
        'numba_threading_layer': threading_layer(),
        'note': 'wall-clock on a shared 2-core machine: compare figures within one run',
    })
    return 0


if __name__ == '__main__':
    sys.exit(main())
