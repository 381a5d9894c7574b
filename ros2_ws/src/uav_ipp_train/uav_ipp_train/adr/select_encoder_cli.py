"""Adaptive ADR encoder choice per scenario, measured and validated on held-out environment maps.

For every scenario label of the held-out dataset (``collect_maps`` with another seed than the fit data, so
other missions), its maps are split by mission into a *selection* half and a *validation* half: the
collector stores a mission's ``maps_per_mission`` maps together, so alternate blocks of that many maps go
to alternate halves (both halves then mix the same policies and steps). The complexity numbers
of the selection half (``encoder_selection.measure_complexity``) feed the documented rule
(``encoder_selection.select_encoder``, docs/adr.md); the validation half is measured the same way, and the
choice is *validated* when its error there is within the rule's tolerance of the best measured encoder's
(``validation_regret`` = its error / best error - 1). ``complexity_order`` ranks the scenarios by boundary
density, the model-free complexity measure (the ranking by unexplained PCA variance is recorded too).

Encoders: ``--pca`` (an artifact) or a PCA of ``--components`` fitted here on ``--dataset`` (all scenarios
pooled, so every scenario is scored by the same basis), plus optional ``--ae`` / ``--uae`` artifacts; all are
scored at the PCA's downsampled resolution.

Example::

    select_encoder --dataset data/maps --heldout data/maps-heldout --ae models/ae.npz --uae models/uae.npz \\
        --out runs/encoder-choice.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Any, Mapping, Sequence

import numpy as np

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.encoders import AutoEncoderMapEncoder, EncoderArtifactError, PCAEncoder, load_encoder
from uav_ipp_train.adr.encoder_fitting import downsample_maps, fit_pca, resolve_preset
from uav_ipp_train.adr.encoder_selection import ENCODER_COST_ORDER, SelectionRule, measure_complexity, select_encoder
from uav_ipp_train.adr.map_dataset import MapDataset
from uav_ipp_train.cli_args import fraction, nonnegative_float, nonnegative_int, positive_int


def scenario_halves(labels: Sequence[str], block: int = 1) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per label with >= 2 blocks: ``(selection, validation)`` indices, alternate blocks of ``block`` maps of
    that label in dataset order (block = maps per mission keeps every mission in one half)."""
    labels_array = np.asarray(labels)
    halves = {}
    for label in sorted(set(labels)):
        indices = np.flatnonzero(labels_array == label)
        in_validation = (np.arange(len(indices)) // max(1, block)) % 2 == 1
        if in_validation.any() and not in_validation.all():
            halves[label] = (indices[~in_validation], indices[in_validation])
    return halves


def _measured_errors(complexity) -> dict[str, float]:
    errors = {kind: getattr(complexity, f'{kind}_heldout_mse', None) for kind in ENCODER_COST_ORDER}
    return {kind: error for kind, error in errors.items() if error is not None}


def select_per_scenario(heldout_small: np.ndarray, labels: Sequence[str], pca: PCAEncoder, *,
                        autoencoders: Mapping[str, AutoEncoderMapEncoder] | None = None,
                        rule: SelectionRule = SelectionRule(), seed: int = 0, block: int = 1) -> dict[str, Any]:
    """Choice, measured numbers and validation per scenario of downsampled held-out maps (module doc);
    ``block``: maps per mission of the held-out dataset."""
    halves = scenario_halves(labels, block)
    skipped = sorted(set(labels) - set(halves))
    scenarios: dict[str, Any] = {}
    for label, (selection_idx, validation_idx) in halves.items():
        measured = {name: measure_complexity(heldout_small[idx], pca=pca, scenario=label, seed=seed,
                                             autoencoders=autoencoders)
                    for name, idx in (('selection', selection_idx), ('validation', validation_idx))}
        choice = select_encoder(measured['selection'], rule)
        errors = _measured_errors(measured['validation'])
        best = min(errors.values())
        regret = errors[choice.kind] / best - 1.0 if choice.kind in errors and best > 0 else None
        validated = (errors[choice.kind] <= best * (1 + rule.tolerance) + rule.absolute_tolerance
                     if choice.kind in errors else None)  # None: the rule recommends an encoder not measured
        scenarios[label] = {'choice': choice.kind, 'reason': choice.reason, 'validated': validated,
                            'validation_regret': regret,
                            'validation_choice': select_encoder(measured['validation'], rule).kind,
                            'selection': measured['selection'].to_dict(),
                            'validation': measured['validation'].to_dict()}

    def order(key):
        return sorted(scenarios, key=lambda label: key(scenarios[label]['selection']))

    return {'rule': dataclasses.asdict(rule), 'scenarios': scenarios, 'skipped_labels': skipped,
            'complexity_order': order(lambda s: s['boundary_density']),
            'complexity_order_by_unexplained_variance': order(lambda s: 1.0 - s['explained_variance_at_k'])}


def format_table(result: Mapping[str, Any]) -> str:
    """The measured numbers and choices as a plain-text table (selection half)."""
    lines = [f"{'scenario':22s} {'EV@k':>6s} {'bnd dens':>8s} {'none':>8s} {'pca':>8s} {'ae':>8s} {'uae':>8s} "
             f"{'ae erased':>9s} {'uae erased':>10s}  choice (validated, regret)"]
    for label, entry in result['scenarios'].items():
        s = entry['selection']
        cells = [f'{v:8.5f}' if v is not None else f"{'-':>8s}"
                 for v in (s['none_heldout_mse'], s['pca_heldout_mse'], s['ae_heldout_mse'], s['uae_heldout_mse'])]
        erased = [f'{v:9.5f}' if v is not None else f"{'-':>9s}"
                  for v in (s['ae_heldout_erased_mse'], s['uae_heldout_erased_mse'])]
        regret = entry['validation_regret']
        lines.append(f"{label:22s} {s['explained_variance_at_k']:6.3f} {s['boundary_density']:8.4f} "
                     f"{' '.join(cells)} {erased[0]} {erased[1]:>10s}  {entry['choice']} "
                     f"({entry['validated']}, {'-' if regret is None else f'{regret:+.1%}'})")
    lines.append(f"complexity order (boundary density): {' < '.join(result['complexity_order'])}")
    return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='select_encoder', description=__doc__.splitlines()[0])
    parser.add_argument('--heldout', required=True, help='held-out map dataset (other missions than the fit data)')
    parser.add_argument('--dataset', help='fit dataset, to fit the PCA when --pca is not given')
    parser.add_argument('--pca', help='PCA artifact (default: fit one on --dataset)')
    parser.add_argument('--ae', help='ae artifact to score')
    parser.add_argument('--uae', help='uae artifact to score')
    parser.add_argument('--components', type=positive_int, default=121, help='PCA components when fitting (11 x 11)')
    parser.add_argument('--downsample-size', type=positive_int, default=None, help='resolution when fitting the PCA')
    parser.add_argument('--tolerance', type=nonnegative_float, default=SelectionRule.tolerance)
    parser.add_argument('--absolute-tolerance', type=nonnegative_float, default=SelectionRule.absolute_tolerance)
    parser.add_argument('--min-explained-variance', type=fraction, default=SelectionRule.min_explained_variance)
    parser.add_argument('--expect-missing-regions', action='store_true',
                        help='prefer uae when its error under erasure is lower (occluded / lost map regions)')
    parser.add_argument('--seed', type=nonnegative_int, default=0)
    parser.add_argument('--out', help='JSON file for the choices and measured numbers')
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.pca is None and args.dataset is None:
        parser.error('give --pca or --dataset (to fit one)')
    rule = SelectionRule(args.tolerance, args.absolute_tolerance, args.min_explained_variance,
                         args.expect_missing_regions)
    try:
        heldout = MapDataset.open(args.heldout)
        if args.pca is not None:
            pca = load_encoder(args.pca, expected_kind='pca', expected_input_shape=heldout.map_shape)
        else:
            fit_set = MapDataset.open(args.dataset)
            preset = resolve_preset('cpu', pca_components=args.components, downsample_size=args.downsample_size,
                                    heldout_fraction=0.0, max_images=None)
            pca = fit_pca(fit_set, preset=preset, seed=args.seed, progress=False)
        autoencoders = {kind: load_encoder(path, expected_kind=kind, expected_input_shape=heldout.map_shape)
                        for kind, path in (('ae', args.ae), ('uae', args.uae)) if path is not None}
        heldout_small, data_sha256 = downsample_maps(heldout, pca.downsample_size)
        result = select_per_scenario(heldout_small, heldout.labels, pca, autoencoders=autoencoders, rule=rule,
                                     seed=args.seed, block=heldout.metadata['info'].get('maps_per_mission', 1))
    except (ValueError, OSError, EncoderArtifactError) as error:
        parser.exit(2, f'select_encoder: error: {error}\n')
    result['heldout'] = {'path': args.heldout, 'n_maps': len(heldout), 'data_sha256': data_sha256}
    print(format_table(result))
    if args.out:
        with atomic_write(args.out, 'w') as f:
            json.dump(result, f, indent=2)
        print(f'select_encoder: wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
