"""`train`: COMA training of the decentralized actors (presets smoke / default / paper).

Examples (``train`` = ``python -m uav_ipp_train.learning.train_cli`` or ``ros2 run uav_ipp_train train``)::

    train --preset smoke --out runs/smoke
    train --preset default --out runs/default --export ros2_ws/src/uav_ipp_agent/uav_ipp_agent/policies/default.pt
    train --preset default --encoder pca --encoder-path models/pca.npz --out runs/pca
    train --resume runs/default                                               # continue after a stop
    train --preset default --workers 1 --out runs/lean     # collection in this process: the least memory
    tensorboard --logdir runs/default/tb

Prints a JSON summary (first / best / last validation, where the policy is); exit status 2 on bad input.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from uav_ipp_agent.actor import ActorPolicy, PolicyArtifactError, encoder_file_for
from uav_ipp_agent.encoders import EncoderArtifactError
from uav_ipp_agent.mission import MissionConfigError
from uav_ipp_sim.terrain import SCENARIOS
from uav_ipp_train.cli_args import nonnegative_float, nonnegative_int, positive_float, positive_int
from uav_ipp_train.learning.evaluation import usable_cores
from uav_ipp_train.learning.training import PRESETS, TRAIN_ENCODER_CHOICES, CheckpointError, Trainer


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='train', description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog='\n'.join(__doc__.splitlines()[2:]))
    parser.add_argument('--preset', choices=sorted(PRESETS), default='default')
    parser.add_argument('--out', help='run folder (checkpoint, policies, history, TensorBoard)')
    parser.add_argument('--resume', metavar='RUN', help='continue the run in this folder (or checkpoint.pt)')
    parser.add_argument('--export', metavar='POLICY_PT',
                        help='copy the best policy (and its encoder) here when training ends')
    group = parser.add_argument_group('overrides of the preset')
    group.add_argument('--mission', dest='mission_path', help='mission YAML (default: the packaged paper setup)')
    group.add_argument('--scenarios', nargs='+', choices=tuple(SCENARIOS))
    group.add_argument('--encoder', choices=TRAIN_ENCODER_CHOICES,
                       help='auto: measure the scenarios\' map complexity, apply the selection rule (docs/adr.md) and '
                            'fly the encoder it picks; the choice and its evidence go into the run folder '
                            '(encoder_choice.json) and every exported policy')
    group.add_argument('--encoder-path', help='encoder artifact (.npz from fit_encoder) for pca / ae / uae')
    group.add_argument('--cycles', type=positive_int)
    group.add_argument('--lookahead', action=argparse.BooleanOptionalAction, default=None,
                       help='the actor reads the lookahead planes (expected gain of each move)')
    group.add_argument('--imitation-cycles', type=nonnegative_int,
                       help='first cycles clone greedy_weighted (behaviour-cloning warm start; needs --lookahead)')
    group.add_argument('--learner', choices=('coma', 'mappo'), help="coma (the paper's) or mappo")
    group.add_argument('--seed', type=nonnegative_int)
    group.add_argument('--threads', type=positive_int, help='torch CPU threads')
    group.add_argument('--workers', type=positive_int,
                       help='mission worker processes stepping the collection missions (default: one per usable '
                            'core, at most the missions of a scenario; 1: in this process, the least memory); the '
                            'batches are the same for any count')
    group.add_argument('--n-envs', type=positive_int, help='missions stepped at once')
    group.add_argument('--episodes-per-cycle', type=positive_int)
    group.add_argument('--eval-every', type=positive_int)
    group.add_argument('--eval-missions', type=positive_int, help='validation missions per scenario')
    group.add_argument('--patience', type=positive_int,
                       help='validations without windowed improvement before stopping')
    group.add_argument('--data-passes', type=positive_int,
                       help="passes over a cycle's batch (COMA data_passes, MAPPO epochs)")
    group.add_argument('--batch-size', type=positive_int, help='agent-samples per gradient step')
    group.add_argument('--actor-lr', type=positive_float, help="the learner's actor Adam rate")
    group.add_argument('--imitation-coef', type=nonnegative_float,
                       help="weight of greedy_weighted's cross-entropy in the actor loss")
    parser.add_argument('--no-progress', action='store_true')
    parser.add_argument('--no-tensorboard', action='store_true')
    return parser


_TRAIN_OVERRIDES = ('mission_path', 'scenarios', 'encoder', 'encoder_path', 'lookahead', 'imitation_cycles', 'cycles',
                    'learner', 'seed', 'threads', 'workers', 'n_envs', 'episodes_per_cycle', 'eval_every',
                    'eval_missions', 'patience')
_COMA_OVERRIDES = ('data_passes', 'batch_size', 'actor_lr', 'imitation_coef')   # of the chosen learner


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.resume:
            ignored = [name for name in _TRAIN_OVERRIDES + _COMA_OVERRIDES
                       if name != 'cycles' and getattr(args, name) is not None]
            if ignored:
                parser.error(f'--resume continues the run as configured; only --cycles may change '
                             f'(got {", ".join("--" + n.replace("_", "-") for n in ignored)})')
            trainer = Trainer.resume(args.resume, cycles=args.cycles, progress=not args.no_progress,
                                     tensorboard=not args.no_tensorboard)
        else:
            if not args.out:
                parser.error('--out is required (or --resume RUN)')
            overrides = {name: getattr(args, name) for name in _TRAIN_OVERRIDES if getattr(args, name) is not None}
            if 'scenarios' in overrides:
                overrides['scenarios'] = tuple(overrides['scenarios'])
            config = PRESETS[args.preset]
            learner = {name: getattr(args, name) for name in _COMA_OVERRIDES if getattr(args, name) is not None}
            if learner and overrides.get('learner', config.learner) == 'mappo':
                if 'data_passes' in learner:
                    learner['epochs'] = learner.pop('data_passes')
                overrides['mappo'] = dataclasses.replace(config.mappo, **learner)
            elif learner:
                overrides['coma'] = dataclasses.replace(config.coma, **learner)
            if 'n_envs' in overrides and 'episodes_per_cycle' not in overrides:
                overrides['episodes_per_cycle'] = overrides['n_envs']
            config = config.replace(**overrides)
            if args.workers is None:   # one per usable core, at most a scenario's missions: the same batches
                config = config.replace(workers=min(usable_cores(), -(-config.n_envs // len(config.scenarios))))
            if (Path(args.out) / 'checkpoint.pt').exists():
                parser.error(f'{args.out} already holds a run: pass --resume {args.out} to continue it')
            trainer = Trainer(config, args.out, progress=not args.no_progress, tensorboard=not args.no_tensorboard)
        try:
            summary = trainer.train()
        finally:
            trainer.close()
        if args.export:
            policy_path = Path(summary['policy'])
            policy = ActorPolicy.load(policy_path)
            encoder = None if policy.encoder is None else encoder_file_for(policy_path)
            summary['exported'] = str(policy.save(args.export, encoder))
    except (ValueError, OSError, MissionConfigError, CheckpointError, PolicyArtifactError,
            EncoderArtifactError) as error:
        print(f'train: error: {error}', file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
