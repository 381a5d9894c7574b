"""Fit an ADR encoder on a map dataset and write its artifact atomically.

The dataset comes from ``collect_maps`` (environment rollouts, the 4 ``features.MAP_CHANNELS`` at full
resolution); the artifact records the dataset's channel names and scenario counts in ``fit``, so
``encoders.load_map_encoder`` can check that an actor feeds it what it was fitted on.

Example::

    fit_encoder --kind pca --dataset data/maps --out models/pca.npz
    fit_encoder --kind uae --dataset data/maps --out models/uae.npz --preset paper --log-dir runs/uae
"""

from __future__ import annotations

import argparse
import json
import sys

from uav_ipp_agent.encoders import ENCODER_KINDS, EncoderArtifactError
from uav_ipp_train.adr.encoder_fitting import PRESETS, fit_encoder, resolve_preset
from uav_ipp_train.adr.map_dataset import MapDataset
from uav_ipp_train.cli_args import nonnegative_float, nonnegative_int, positive_float, positive_int


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='fit_encoder', description=__doc__.splitlines()[0])
    parser.add_argument('--kind', choices=ENCODER_KINDS, required=True)
    parser.add_argument('--dataset', required=True, help='map dataset directory (see map_dataset.py)')
    parser.add_argument('--out', required=True, help='artifact path (.npz)')
    parser.add_argument('--preset', choices=sorted(PRESETS), default='cpu')
    parser.add_argument('--seed', type=nonnegative_int, default=0)
    parser.add_argument('--log-dir', default=None, help='TensorBoard log directory')
    parser.add_argument('--no-progress', action='store_true')
    overrides = parser.add_argument_group('preset overrides')
    overrides.add_argument('--max-images', type=positive_int)
    overrides.add_argument('--downsample-size', type=positive_int)
    overrides.add_argument('--components', dest='pca_components', type=positive_int)
    overrides.add_argument('--pca-batch-size', type=positive_int)
    overrides.add_argument('--epochs', dest='ae_epochs', type=positive_int)
    overrides.add_argument('--batch-size', dest='ae_batch_size', type=positive_int)
    overrides.add_argument('--learning-rate', dest='ae_learning_rate', type=positive_float)
    overrides.add_argument('--loss', dest='ae_loss', choices=('mse', 'bce'))
    overrides.add_argument('--tied-weights', dest='ae_tied_weights', action='store_true', default=None)
    overrides.add_argument('--weight-decay', dest='ae_weight_decay', type=nonnegative_float)
    overrides.add_argument('--uae-candidates', type=positive_int)
    overrides.add_argument('--threads', type=positive_int,
                           help="CPU threads of the fit (torch and BLAS; the preset's: 1). A fit's bits depend on it")
    return parser


_OVERRIDES = ('max_images', 'downsample_size', 'pca_components', 'pca_batch_size', 'ae_epochs', 'ae_batch_size',
              'ae_learning_rate', 'ae_loss', 'ae_tied_weights', 'ae_weight_decay', 'uae_candidates', 'threads')


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        preset = resolve_preset(args.preset, **{name: getattr(args, name) for name in _OVERRIDES})
        dataset = MapDataset.open(args.dataset)
        if len(dataset) == 0:
            raise ValueError(f'dataset {args.dataset} holds no maps')
        encoder = fit_encoder(args.kind, dataset, preset=preset, seed=args.seed, log_dir=args.log_dir,
                              progress=not args.no_progress)
        dataset_info = dataset.metadata['info']
        encoder.fit_info['dataset'] = {'path': str(dataset.path), 'n_maps': len(dataset),
                                       'scenario_counts': dataset.scenario_counts(),
                                       'source': dataset_info.get('source')}
        if 'channels' in dataset_info:
            encoder.fit_info['channels'] = list(dataset_info['channels'])
        path = encoder.save(args.out)
    except (ValueError, OSError, EncoderArtifactError) as error:  # missing/corrupt dataset, too few maps, ...
        parser.exit(2, f'fit_encoder: error: {error}\n')
    summary = {key: value for key, value in encoder.fit_info.items() if key not in ('history', 'preset')}
    print(json.dumps({'artifact': str(path), 'kind': encoder.kind, 'input_shape': encoder.input_shape,
                      'output_shape': encoder.output_shape, 'preset': preset.name, **summary}, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
