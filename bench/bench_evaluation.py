"""Benchmark held-out evaluation: missions/s of `run_missions` now against its earlier form, same run, same missions.

What an evaluated mission costs per step: the team policy's decision, the team step and the metrics of the
global map (`evaluation._record` reads them at every step, for the curves). Two columns, in alternating rounds
on the same missions, so they see the same machine load:
- `now`: `mission_metrics` in one numba pass, and a paper actor (lookahead off) deciding from planes whose
  lookahead planes are left zero (`BatchedMissions.actor_observations(lookahead=False)`);
- `before`: the four numpy metric functions (`uav_ipp_sim.metrics`' definitions, what `mission_metrics` was) and
  the full actor planes (what `ActorTeamPolicy` used to observe).
Both must fly the same paths and give the same curves (to ~1e-13, the one-pass sums' order); the benchmark
checks that and fails otherwise. Policies: `greedy` (the baselines decide from the belief, not from the planes)
and a paper `none` actor with freshly initialised weights (seeded; the cost does not depend on the weights).
Also the metrics alone, per 493 x 493 map, on 1 and 2 numba threads. Each figure is the fastest of its rounds.

    source scripts/env.sh && python bench/bench_evaluation.py                 # ~1-2 minutes
    python bench/bench_evaluation.py --missions 20 --rounds 3

Prints a table and writes bench-results/evaluation.json.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'bench'))
for package in ('uav_ipp_agent', 'uav_ipp_sim', 'uav_ipp_train'):
    sys.path.insert(0, str(REPO / 'ros2_ws' / 'src' / package))

import numba  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from benchlib import time_call, write_report  # noqa: E402

from uav_ipp_agent.actor import ActorInputSpec, ActorNetwork, ActorPolicy  # noqa: E402
from uav_ipp_agent.features import PlanningGrid  # noqa: E402
from uav_ipp_agent.mission import load_mission  # noqa: E402
from uav_ipp_sim import batched_world, team_policies  # noqa: E402
from uav_ipp_sim.batched_world import BatchedMissions  # noqa: E402
from uav_ipp_sim.metrics import covered_area, f1_score, mission_metrics, rmse, roi_entropy  # noqa: E402
from uav_ipp_sim.world import held_out_seeds  # noqa: E402
from uav_ipp_train.learning.evaluation import run_missions  # noqa: E402


def numpy_metrics(logodds, truth, interest, seen) -> dict:
    """The metrics as `mission_metrics` computed them before the one-pass kernel."""
    return {'roi_entropy': roi_entropy(logodds, interest), 'f1': f1_score(logodds, truth),
            'rmse': rmse(logodds, truth), 'covered_area': covered_area(seen)}


class EarlierForm:
    """Context: `run_missions` as before (numpy metrics, full actor planes), undone on exit."""

    def __enter__(self):
        self.saved = batched_world.mission_metrics, team_policies.observe
        observe = self.saved[1]
        batched_world.mission_metrics = numpy_metrics
        team_policies.observe = lambda missions, policy, chunk=16, all_planes=True: observe(missions, policy, chunk)
        return self

    def __exit__(self, *exc):
        batched_world.mission_metrics, team_policies.observe = self.saved


def time_metrics(config, repeats: int = 20) -> dict:
    """ms per map of the numpy definitions and of the kernel (1 and 2 threads), on a map after a full mission."""
    missions = BatchedMissions(config, 1)
    missions.reset([7])
    rng = np.random.default_rng(0)
    for _ in range(config.budget):
        masks = missions.action_masks()
        missions.step(np.argmax(rng.random(masks.shape) * masks, axis=-1))
    args = missions.global_logodds(0), missions.truth[0], missions.stack.interest[0], missions.seen[0]

    def best(fn) -> float:
        return time_call(fn, repeats)['min_s'] * 1e3

    previous = numba.get_num_threads()
    figures = {'numpy_ms': best(lambda: numpy_metrics(*args))}
    for threads in sorted({1, min(2, numba.config.NUMBA_NUM_THREADS)}):
        numba.set_num_threads(threads)
        figures[f'kernel_{threads}_threads_ms'] = best(lambda: mission_metrics(*args))
    numba.set_num_threads(previous)
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--missions', type=int, default=20, help='held-out missions per policy and round')
    parser.add_argument('--n-envs', type=int, default=10, help='missions at once (evaluate\'s default)')
    parser.add_argument('--rounds', type=int, default=2, help='alternating rounds of both forms')
    args = parser.parse_args(argv)
    config = load_mission()
    torch.manual_seed(0)
    actor = ActorPolicy(ActorNetwork(ActorInputSpec.for_encoder(None, PlanningGrid(config).shape)), None)
    policies = {'greedy': lambda: team_policies.make_team_policy('greedy', config),
                'coma-none (paper actor)': lambda: team_policies.ActorTeamPolicy(actor)}
    seeds = held_out_seeds(args.missions)
    print(f'bench_evaluation: {args.missions} missions per policy, {args.n_envs} at once, {args.rounds} rounds, '
          f'numba threads {numba.get_num_threads()}')
    run_missions(config, policies['greedy'](), seeds[:1], n_envs=1, keep_maps=0)   # compile / load the kernels
    results = []
    for name, make in policies.items():
        seconds = {'now': [], 'before': []}
        curves = {}
        for _ in range(args.rounds):
            for form in ('before', 'now'):
                with EarlierForm() if form == 'before' else contextlib.nullcontext():
                    start = time.perf_counter()
                    curves[form] = run_missions(config, make(), seeds, n_envs=args.n_envs, keep_maps=0)
                    seconds[form].append(time.perf_counter() - start)
        now, before = curves['now'], curves['before']
        if not np.array_equal(now.paths, before.paths):
            print(f'bench_evaluation: {name} flew other paths in the two forms', file=sys.stderr)
            return 1
        deviation = max(float(np.max(np.abs(now.metrics[m] - before.metrics[m]))) for m in now.metrics)
        if deviation > 1e-10:
            print(f'bench_evaluation: {name} curves differ by {deviation:.2e} between the forms', file=sys.stderr)
            return 1
        row = {'policy': name, 'missions': args.missions, 'n_envs': args.n_envs,
               'before_missions_per_s': args.missions / min(seconds['before']),
               'now_missions_per_s': args.missions / min(seconds['now']),
               'max_curve_difference': deviation}
        row['speedup'] = row['now_missions_per_s'] / row['before_missions_per_s']
        results.append(row)
    metrics = time_metrics(config)
    print()
    print('| policy | before missions/s | now missions/s | x before | max curve difference |')
    print('|---|---|---|---|---|')
    for r in results:
        print(f'| {r["policy"]} | {r["before_missions_per_s"]:.2f} | {r["now_missions_per_s"]:.2f} | '
              f'{r["speedup"]:.2f}x | {r["max_curve_difference"]:.1e} |')
    print()
    print('metrics per 493 x 493 map: numpy ' + f'{metrics["numpy_ms"]:.2f} ms, ' + ', '.join(
        f'kernel on {k.split("_")[1]} thread(s) {v:.2f} ms' for k, v in metrics.items() if k.startswith('kernel')))
    write_report('evaluation', {'policies': results, 'metrics_per_map': metrics})
    return 0


if __name__ == '__main__':
    sys.exit(main())
