"""Compare the UAE objectives (paper Eq. 15 with a discriminator, `gan`, vs the sampled worst-erasure adversary,
`worst_erasure`) and the plain AE, on the same maps and the same fixed held-out erasures.

Maps: environment maps of the batched world (the encoders' real input: `map_collection.rollout_map_source`,
the training scenarios flown by the baseline planners), area-downsampled to 32 x 32. Each model is fitted
with the `cpu` preset (epochs as given) and the same seeds; reported: held-out reconstruction MSE of clean
maps and of maps with random rectangles erased (what the UAE exists for), fit seconds. Several seeds, mean
and spread. Prints a table and writes ``bench-results/uae.json``.

    source scripts/env.sh && python bench/bench_uae.py [--missions 96] [--epochs 15] [--seeds 0 1 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402

VARIANTS = {'ae': (False, 'gan'), 'uae_gan': (True, 'gan'), 'uae_worst_erasure': (True, 'worst_erasure')}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--missions', type=int, default=96)
    parser.add_argument('--epochs', type=int, default=15)
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    parser.add_argument('--scenarios', nargs='+', default=['strip', 'corner', 'middle_strip'])
    args, _ = parser.parse_known_args(argv)
    import torch

    from uav_ipp_agent.mission import load_mission
    from uav_ipp_train.adr.encoder_auto import collect_downsampled
    from uav_ipp_train.adr.encoder_fitting import resolve_preset, train_autoencoder

    torch.set_num_threads(2)
    config = load_mission()
    maps, _ = collect_downsampled(config, args.scenarios, args.missions, 4, 32, seed=11)
    results = {name: [] for name in VARIANTS}
    for seed in args.seeds:
        for name, (adversarial, objective) in VARIANTS.items():
            preset = dataclasses.replace(resolve_preset('cpu'), ae_epochs=args.epochs, heldout_fraction=0.2,
                                         uae_objective=objective)
            encoder = train_autoencoder(maps, adversarial=adversarial, preset=preset, seed=seed, progress=False)
            info = encoder.fit_info
            results[name].append({'seed': seed, 'heldout_recon_mse': info['heldout_recon_mse'],
                                  'heldout_erased_recon_mse': info['heldout_erased_recon_mse'],
                                  'fit_seconds': info['fit_seconds']})
    summary = {}
    for name, rows in results.items():
        summary[name] = {key: {'mean': float(np.mean([r[key] for r in rows])),
                               'std': float(np.std([r[key] for r in rows]))}
                         for key in ('heldout_recon_mse', 'heldout_erased_recon_mse', 'fit_seconds')}
    figures = {'config': {'missions': args.missions, 'maps': int(len(maps)), 'epochs': args.epochs,
                          'seeds': args.seeds, 'scenarios': args.scenarios, 'preset': 'cpu', 'heldout_fraction': 0.2},
               'runs': results, 'summary': summary}
    print(f"{'model':20} {'clean MSE':>20} {'erased MSE':>20} {'fit s':>8}")
    for name, entry in summary.items():
        clean, erased = entry['heldout_recon_mse'], entry['heldout_erased_recon_mse']
        print(f"{name:20} {clean['mean']:.5f} +- {clean['std']:.5f}  {erased['mean']:.5f} +- {erased['std']:.5f} "
              f"{entry['fit_seconds']['mean']:8.1f}")
    benchlib.write_report('uae', figures)
    return 0


if __name__ == '__main__':
    sys.exit(main())
