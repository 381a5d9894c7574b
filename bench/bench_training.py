"""Benchmark COMA training per ADR encoder (none / pca / ae): cycle time, env-step cost, decision latency, RSS.

* Wall time per training cycle (collect + learner update) and per 1,000 environment team-steps, for the
  ``default`` preset's batch (30 missions per cycle, 4 UAVs, 14 steps), torch on 2 threads. Each encoder runs
  in a fresh spawned process so its peak RSS (VmHWM) is its own. ``--n-envs 10 30`` also times the batch
  flown in rounds of fewer missions at a time (the same episodes per cycle; resident maps scale with it).
* Actor decision latency per UAV on 1 thread, as the agent node decides: actor planes of one UAV
  (features.actor_planes) + its encoder inputs from the incrementally kept area grid
  (BeliefStack.area_channels) and the encoder (pca / ae only) + the actor forward + the masked choice
  (actor_inference's kernels; the same forward through torch is timed beside it, `..._through_torch`).
  The full-resolution path the encoders had before (features.map_channels, then the encoder's own
  downsampling) is timed beside it as `map_channels` / `decision_<kind>_full_resolution`.
* Targets (issue 15): cycle <= 1.25 x none, decision <= 1 ms p50, peak RSS <= 500 MiB, for every encoder.
  Where the peak goes is printed beside it: the RSS after the imports (before any mission), the bytes of the
  missions' arrays (`BatchedMissions.mission_nbytes`), and the rest.
* The machine is shared, and one process per encoder sees only its own stretch of it (measured, 3 cycles, one
  process each: ae 1.05x to 1.76x none over five runs of the same code). So the encoders run ``--rounds`` times in
  turn and each keeps its fastest round (the least disturbed one), with every round's cycle time beside it;
  peak RSS is the largest over the rounds. The ``--n-envs`` and ``--workers`` variants take their turns within
  the same rounds, so that in-process and worker figures come from the same stretch too.

The pca / ae artifacts here are *unfitted* (random orthonormal components, an untrained autoencoder of the
fitted architecture): their compute cost does not depend on the weights, and the benchmark must not depend
on a fitted model being present. Prints a table and writes ``bench-results/training.json``.

    source scripts/env.sh && python bench/bench_training.py [--cycles 3] [--rounds 2] [--decisions 200] [--n-envs 10 30]
"""
from __future__ import annotations

import argparse
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402

ENCODERS = ('none', 'pca', 'ae')


def make_encoder_artifact(kind: str, path: Path, grid_size: int) -> Path | None:
    """An unfitted encoder of the fitted shapes (see module doc); None for 'none'."""
    from uav_ipp_agent.encoders import AutoEncoderMapEncoder, ConvAutoEncoder, PCAEncoder
    from uav_ipp_agent.features import MAP_CHANNELS

    shape = (len(MAP_CHANNELS), grid_size, grid_size)
    if kind == 'none':
        return None
    if kind == 'pca':
        rng = np.random.default_rng(0)
        components = np.stack([np.linalg.qr(rng.normal(size=(32 * 32, 121)))[0].T for _ in range(shape[0])])
        encoder = PCAEncoder(shape, components, np.full((shape[0], 32 * 32), 0.5, np.float32))
    else:
        encoder = AutoEncoderMapEncoder('ae', shape, ConvAutoEncoder(shape[0]))
    return encoder.save(path)


def proc_status_mib(field: str) -> float:
    with open('/proc/self/status') as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ':')) / 1024


def training_worker(kind: str, encoder_path: str | None, run_dir: str, cycles: int, n_envs: int | None,
                    workers: int, queue) -> None:
    """Spawned: build the default-preset trainer for one encoder, time `cycles` cycles after one warm-up."""
    import resource

    from uav_ipp_train.learning.training import PRESETS, Trainer

    libraries = proc_status_mib('VmRSS')                     # what every training process holds before a mission
    config = PRESETS['default'].replace(encoder=kind, encoder_path=encoder_path or '', threads=2, workers=workers)
    if n_envs:
        config = config.replace(n_envs=n_envs)
    trainer = Trainer(config, run_dir, tensorboard=False)
    missions = sum(world.mission_nbytes for _, world in trainer.groups if hasattr(world, 'mission_nbytes')) / 2**20
    trainer.train_cycle()                                    # warm-up: numba / torch first calls
    rows = [trainer.train_cycle() for _ in range(cycles)]
    trainer.close()
    worker_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024 if workers > 1 else 0.0
    team_steps = config.episodes_per_cycle * trainer.budget
    collect = float(np.median([r['collect_s'] for r in rows]))
    update = float(np.median([r['update_s'] for r in rows]))
    queue.put({'cycle_s': collect + update, 'collect_s': collect, 'update_s': update,
               'collect_per_1000_team_steps_s': collect / team_steps * 1000,
               'cycle_per_1000_team_steps_s': (collect + update) / team_steps * 1000,
               'team_steps_per_cycle': team_steps, 'agent_samples_per_cycle': team_steps * trainer.n_agents,
               'cycles_timed': cycles, 'n_envs': config.n_envs, 'workers': workers,
               'peak_rss_mib': proc_status_mib('VmHWM'), 'largest_mission_worker_peak_rss_mib': worker_peak,
               'rss_after_imports_mib': libraries, 'mission_arrays_mib': missions})


def fastest_rounds(encoder_paths: dict, run_dir: Path, variants: dict, rounds: int, cycles: int) -> dict:
    """Every variant (label -> (n_envs, workers)) and every encoder timed `rounds` times, all in turn within each
    round (variant 1: none, pca, ae; variant 2: ...; then again), so every ratio between them comes from the same
    stretch of the machine. Per variant and encoder: its fastest round's figures, every round's cycle seconds,
    and the largest peak RSS of its rounds."""
    runs = {label: {kind: [] for kind in encoder_paths} for label in variants}
    for r in range(rounds):
        for label, (n_envs, workers) in variants.items():
            for kind, path in encoder_paths.items():
                runs[label][kind].append(run_training(kind, path, run_dir / f'run-{kind}-{label}-r{r}', cycles,
                                                      n_envs, workers))
    best = {label: {} for label in variants}
    for label, by_kind in runs.items():
        for kind, rows in by_kind.items():
            best[label][kind] = dict(min(rows, key=lambda row: row['cycle_s']))
            best[label][kind]['rounds_cycle_s'] = [row['cycle_s'] for row in rows]
            for key in ('peak_rss_mib', 'largest_mission_worker_peak_rss_mib', 'rss_after_imports_mib'):
                best[label][kind][key] = max(row[key] for row in rows)
    return best


def run_training(kind: str, encoder_path: Path | None, run_dir: Path, cycles: int, n_envs: int | None = None,
                 workers: int = 1) -> dict:
    spawn = multiprocessing.get_context('spawn')
    queue = spawn.Queue()
    worker = spawn.Process(target=training_worker, args=(kind, str(encoder_path) if encoder_path else None,
                                                         str(run_dir), cycles, n_envs, workers, queue))
    worker.start()
    try:
        stats = queue.get(timeout=1800)
    finally:
        worker.join()
    if worker.exitcode != 0:
        raise RuntimeError(f'training benchmark for {kind} failed (exit {worker.exitcode})')
    return stats


def decision_latency(encoder_paths: dict, repeats: int) -> dict:
    """Per-UAV decision seconds on 1 thread, interleaved over encoders so shared-machine load hits all alike."""
    import torch

    from uav_ipp_agent.actor import (
        ActorArchitecture,
        ActorInputSpec,
        ActorNetwork,
        ActorPolicy,
        actor_inputs,
        bounded_policy,
    )
    from uav_ipp_agent.encoders import load_encoder
    from uav_ipp_agent.features import actor_planes
    from uav_ipp_agent.mission import load_mission
    from uav_ipp_sim.batched_world import BatchedMissions

    torch.set_num_threads(1)
    config = load_mission()
    missions = BatchedMissions(config, n_envs=1)
    missions.reset([3])
    rng = np.random.default_rng(0)
    for _ in range(config.budget // 2):                      # a mission halfway through its budget
        masks = missions.action_masks()[0]
        missions.step(np.array([[rng.choice(np.flatnonzero(m)) for m in masks]]))
    agent, n = 1, config.n_agents
    policies = {}
    for kind, path in encoder_paths.items():
        encoder = None if path is None else load_encoder(path)
        spec = ActorInputSpec.for_encoder(encoder, lookahead=True)   # the shipped kind of actor
        policies[kind] = ActorPolicy(ActorNetwork(spec, ActorArchitecture()).eval(), encoder)
    mask = missions.action_masks()[0, agent:agent + 1]
    m = int(missions.agent_maps[0, agent])
    missions.stack.enable_area(32)   # as an ADR agent keeps it from its first measurement on

    def lookahead_of_one_uav():
        return missions.lookahead.normalized(missions.stack.logodds, [m], missions.nodes[0, agent:agent + 1], mask)

    def planes_of_one_uav():
        return actor_planes(missions.grid, [agent], n, missions.remaining[0, agent:agent + 1], config.budget,
                            missions.nodes[0, agent:agent + 1], missions.nodes[0][None], missions.links[0, agent][None],
                            missions.stack.pooled_mean(m)[None], missions.bounds[0, agent:agent + 1],
                            missions.bounds[0][None], lookahead_of_one_uav())

    def encoder_inputs_of_one_uav():
        return missions.stack.area_channels(m, missions.bounds[0, agent], missions.bounds[0], missions.links[0, agent])

    def decide(policy, full_resolution=False):
        planes = planes_of_one_uav()
        features = None
        if policy.uses_map_channels:
            features = (policy.encode_maps(missions.map_channels(0, agent)[None]) if full_resolution
                        else policy.encode_inputs(encoder_inputs_of_one_uav()[None]))
        return policy.act(planes, mask, features)

    fixed_planes = planes_of_one_uav()

    def torch_forward(policy):       # what deciding cost before actor_inference: the torch network
        with torch.no_grad():
            return bounded_policy(policy.network(*actor_inputs(policy.spec, fixed_planes)), mask, 0.0).numpy()

    parts = {'planes': planes_of_one_uav, 'lookahead': lookahead_of_one_uav,
             'map_channels': lambda: missions.map_channels(0, agent), 'encoder_inputs': encoder_inputs_of_one_uav,
             'forward': lambda: policies['none'].probabilities(fixed_planes, mask),
             'forward_torch': lambda: torch_forward(policies['none'])}
    functions = {f'decision_{kind}': (lambda p=p: decide(p)) for kind, p in policies.items()}
    functions.update({f'decision_{kind}_full_resolution': (lambda p=p: decide(p, True))
                      for kind, p in policies.items() if p.uses_map_channels})
    functions.update(parts)
    samples = {name: [] for name in functions}
    for function in functions.values():
        function()
    for _ in range(repeats // 10):
        for name, function in functions.items():
            for _ in range(10):
                t0 = time.perf_counter()
                function()
                samples[name].append(time.perf_counter() - t0)
    return {name: {'median_ms': float(np.median(s)) * 1e3, 'p90_ms': float(np.percentile(s, 90)) * 1e3,
                   'min_ms': float(min(s)) * 1e3} for name, s in samples.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--cycles', type=int, default=3, help='timed training cycles per encoder (after 1 warm-up)')
    parser.add_argument('--rounds', type=int, default=2,
                        help='times every encoder is timed, in turn; each keeps its fastest round')
    parser.add_argument('--decisions', type=int, default=200, help='timed decisions per encoder')
    parser.add_argument('--n-envs', type=int, nargs='+', help="missions flown at once (default: the preset's); "
                        'the first value gives the main table, the others are timed beside it')
    parser.add_argument('--workers', type=int, nargs='*',
                        help='also time collection in this many mission worker processes (train --workers), at the '
                             'first --n-envs; peak RSS then is the trainer\'s, the largest worker\'s beside it '
                             '(default: the usable cores, train\'s default, when there are 2 or more; none to skip)')
    args, _ = parser.parse_known_args(argv)
    from uav_ipp_agent.mission import load_mission
    from uav_ipp_train.learning.evaluation import usable_cores
    from uav_ipp_train.learning.training import PRESETS

    if args.workers is None:
        args.workers = [usable_cores()] if usable_cores() > 1 else []

    grid_size = load_mission().grid_size
    sweep = args.n_envs or [PRESETS['default'].n_envs]
    figures: dict = {'config': {'preset': 'default', 'cycles': args.cycles, 'rounds': args.rounds,
                                'decisions': args.decisions,
                                'train_threads': 2, 'decision_threads': 1, 'n_envs': sweep, 'workers': args.workers},
                     'encoders': {}, 'by_n_envs': {}}
    with tempfile.TemporaryDirectory(prefix='bench-training-') as tmp:
        tmp = Path(tmp)
        paths = {kind: make_encoder_artifact(kind, tmp / f'{kind}.npz', grid_size) for kind in ENCODERS}
        variants = {**{f'n{n_envs}': (n_envs, 1) for n_envs in sweep},
                    **{f'w{workers}': (sweep[0], workers) for workers in args.workers}}
        best = fastest_rounds(paths, tmp, variants, args.rounds, args.cycles)
        figures['by_n_envs'] = {str(n_envs): best[f'n{n_envs}'] for n_envs in sweep}
        figures['encoders'] = figures['by_n_envs'][str(sweep[0])]
        figures['by_workers'] = {}
        for workers in args.workers:
            runs = best[f'w{workers}']
            for kind in ENCODERS:
                runs[kind]['cycle_time_vs_in_process'] = runs[kind]['cycle_s'] / figures['encoders'][kind]['cycle_s']
                runs[kind]['collect_time_vs_in_process'] = (runs[kind]['collect_s']
                                                            / figures['encoders'][kind]['collect_s'])
                # the trainer's peak plus every worker at the largest one's (their peaks need not coincide)
                runs[kind]['all_processes_peak_rss_mib_at_most'] = (
                    runs[kind]['peak_rss_mib'] + workers * runs[kind]['largest_mission_worker_peak_rss_mib'])
            figures['by_workers'][str(workers)] = runs
        latency = decision_latency(paths, args.decisions)
    for kind in ENCODERS:
        figures['encoders'][kind]['decision_ms'] = latency[f'decision_{kind}']
        figures['encoders'][kind]['meets_1ms_decision_target'] = latency[f'decision_{kind}']['median_ms'] <= 1.0
        if f'decision_{kind}_full_resolution' in latency:
            figures['encoders'][kind]['decision_full_resolution_ms'] = latency[f'decision_{kind}_full_resolution']
    figures['decision_parts_ms'] = {'actor_planes': latency['planes'], 'lookahead_gains': latency['lookahead'],
                                    'map_channels_full_resolution': latency['map_channels'],
                                    'encoder_inputs': latency['encoder_inputs'],
                                    'actor_forward_and_policy': latency['forward'],
                                    'actor_forward_and_policy_through_torch': latency['forward_torch']}
    for runs in figures['by_n_envs'].values():
        for kind in ENCODERS:
            entry = runs[kind]
            entry['cycle_time_vs_none'] = entry['cycle_s'] / runs['none']['cycle_s']
            entry['meets_1_25x_cycle_target'] = entry['cycle_time_vs_none'] <= 1.25
            entry['meets_500mib_rss_target'] = entry['peak_rss_mib'] <= 500
    print(f"{'encoder':8} {'n_envs':>6} {'cycle s':>8} {'collect s':>9} {'update s':>9} {'s/1k steps':>10} "
          f"{'x none':>7} {'decide ms':>9} {'peak MiB':>8}")
    memory = []
    for runs in figures['by_n_envs'].values():
        for kind in ENCODERS:
            e = runs[kind]
            print(f"{kind:8} {e['n_envs']:6d} {e['cycle_s']:8.2f} {e['collect_s']:9.2f} {e['update_s']:9.2f} "
                  f"{e['cycle_per_1000_team_steps_s']:10.2f} {e['cycle_time_vs_none']:7.2f} "
                  f"{figures['encoders'][kind]['decision_ms']['median_ms']:9.2f} {e['peak_rss_mib']:8.0f}  "
                  f"(rounds: {', '.join(f'{c:.2f}' for c in e['rounds_cycle_s'])} s)")
            memory.append(f"{kind:8} {e['n_envs']:6d} memory: {e['rss_after_imports_mib']:.0f} MiB after the imports, "
                          f"{e['mission_arrays_mib']:.0f} MiB of mission arrays "
                          f"({e['mission_arrays_mib'] / e['n_envs']:.1f} per mission), "
                          f"{e['peak_rss_mib'] - e['rss_after_imports_mib'] - e['mission_arrays_mib']:.0f} MiB "
                          "more at the peak (compiled kernels, torch's passes, validation)")
    print('\n'.join(memory))
    for workers, runs in figures['by_workers'].items():
        for kind in ENCODERS:
            e = runs[kind]
            print(f"{kind:8} {e['n_envs']:6d} in {workers} mission workers: cycle {e['cycle_s']:.2f} s "
                  f"({e['cycle_time_vs_in_process']:.2f}x in process), collect {e['collect_s']:.2f} s "
                  f"({e['collect_time_vs_in_process']:.2f}x), peak RSS trainer {e['peak_rss_mib']:.0f} MiB, "
                  f"largest worker {e['largest_mission_worker_peak_rss_mib']:.0f} MiB, at most "
                  f"{e['all_processes_peak_rss_mib_at_most']:.0f} MiB in all")
    benchlib.write_report('training', figures)
    return 0


if __name__ == '__main__':
    sys.exit(main())
