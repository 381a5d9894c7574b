"""The training loop: resume == uninterrupted, the smoke preset learns, the evaluation reward is real,
checkpoints and policies are refused when corrupted, the CLI."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from uav_ipp_agent.actor import ActorArchitecture, ActorPolicy, PolicyArtifactError
from uav_ipp_agent.features import ACTOR_PLANES
from uav_ipp_sim.team_policies import ActorTeamPolicy
from uav_ipp_train.learning.coma import ComaConfig
from uav_ipp_train.learning.critic import CriticArchitecture
from uav_ipp_train.learning.evaluation import run_missions, usable_cores
from uav_ipp_train.learning.mappo import MappoConfig, MappoLearner
from uav_ipp_train.learning.train_cli import main as train_main
from uav_ipp_train.learning.training import (
    PRESETS,
    VALIDATION_SEED_BASE,
    CheckpointError,
    EarlyStopping,
    TrainConfig,
    Trainer,
    without_timings,
)

P = len(ACTOR_PLANES)  # actor planes per UAV

TINY = TrainConfig(preset='test', scenarios=('strip',), n_envs=2, episodes_per_cycle=2, cycles=2, eps_anneal_cycles=4,
                   coma=ComaConfig(data_passes=2, batch_size=40, actor_lr=1e-3, critic_lr=1e-3),
                   actor=ActorArchitecture(conv_channels=(8,), conv_strides=(2,), hidden=(16,)),
                   critic=CriticArchitecture(conv_channels=(8,), conv_strides=(2,), hidden=(16,)),
                   eval_every=1, eval_missions=2, checkpoint_every=1, threads=1)


@pytest.mark.parametrize('learner', ['coma', 'mappo'])
def test_resume_gives_the_same_next_update_as_an_uninterrupted_run(tmp_path, learner):
    config = TINY.replace(learner=learner, mappo=MappoConfig(epochs=2, batch_size=40, actor_lr=1e-3, critic_lr=1e-3))
    straight = Trainer(config, tmp_path / 'straight', tensorboard=False)
    straight.train()
    interrupted = Trainer(config.replace(cycles=1), tmp_path / 'resumed', tensorboard=False)
    interrupted.train()
    resumed = Trainer.resume(tmp_path / 'resumed', cycles=2, tensorboard=False)
    assert resumed.cycle == 1 and isinstance(resumed.learner, MappoLearner) == (learner == 'mappo')
    resumed.train()
    for name, tensor in straight.learner.state_dict()['actor'].items():
        assert torch.equal(tensor, resumed.learner.actor.state_dict()[name]), name
    for net in ('critic', 'target_critic') if learner == 'coma' else ('critic',):
        for name, tensor in straight.learner.state_dict()[net].items():
            assert torch.equal(tensor, resumed.learner.state_dict()[net][name]), (net, name)
    assert without_timings(straight.history) == without_timings(resumed.history)
    assert straight.evaluations == resumed.evaluations
    assert resumed.rng.bit_generator.state == straight.rng.bit_generator.state


def test_checkpoint_metadata_and_corruption(tmp_path):
    trainer = Trainer(TINY.replace(cycles=1), tmp_path / 'run', tensorboard=False)
    trainer.train()
    path = tmp_path / 'run' / 'checkpoint.pt'
    state = torch.load(path, weights_only=True)
    assert state['config'] == TINY.replace(cycles=1).to_dict()
    assert state['progress'] == {'cycle': 1, 'episodes': 2, 'env_steps': 2 * 14}
    assert {'actor_optimizer', 'critic_optimizer', 'target_critic'} <= set(state['learner'])
    assert state['encoder'] == {'kind': 'none', 'sha256': None}
    assert not list((tmp_path / 'run').glob('.*.tmp'))          # atomic writes leave no temp files
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match='corrupted'):
        Trainer.resume(tmp_path / 'run')
    with pytest.raises(CheckpointError, match='does not exist'):
        Trainer.resume(tmp_path / 'nowhere')


def test_policy_artifact_flies_the_same_and_refuses_corruption(tmp_path):
    trainer = Trainer(TINY.replace(cycles=1), tmp_path / 'run', tensorboard=False)
    trainer.train()
    policy = ActorPolicy.load(tmp_path / 'run' / 'last_policy.pt', expected_grid_shape=(11, 11))
    missions = trainer.groups[0][1]
    missions.reset([5, 6])
    planes = missions.actor_observations().reshape(-1, P, 11, 11)
    masks = missions.action_masks().reshape(-1, 6)
    np.testing.assert_array_equal(policy.act(planes, masks), trainer.policy.act(planes, masks))
    assert policy.info['cycle'] == 1 and policy.info['train_config']['preset'] == 'test'
    chosen = policy.act(planes, masks)
    assert masks[np.arange(len(chosen)), chosen].all()

    raw = (tmp_path / 'run' / 'last_policy.pt').read_bytes()
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0xFF
    (tmp_path / 'flipped.pt').write_bytes(bytes(flipped))
    with pytest.raises(PolicyArtifactError, match='corrupted'):
        ActorPolicy.load(tmp_path / 'flipped.pt')
    (tmp_path / 'short.pt').write_bytes(raw[:1000])
    with pytest.raises(PolicyArtifactError, match='corrupted'):
        ActorPolicy.load(tmp_path / 'short.pt')
    with pytest.raises(PolicyArtifactError, match='11, 11'):
        ActorPolicy.load(tmp_path / 'run' / 'last_policy.pt', expected_grid_shape=(21, 21))


class _Exploit:
    def __reduce__(self):
        return (print, ('unpickled code ran',))


def test_policy_loading_runs_no_pickled_code(tmp_path):
    torch.save({'format': 'uav_ipp_actor', 'payload': _Exploit()}, tmp_path / 'evil.pt')
    with pytest.raises(PolicyArtifactError, match='corrupted or not a policy'):
        ActorPolicy.load(tmp_path / 'evil.pt')


def test_evaluation_reports_the_real_reward(tmp_path):
    """Defect: an evaluation reward that is always ~0. The validation return is the sum of the step
    rewards alpha * u + beta the missions actually produced. The trainer validates in its collection world
    (no second set of maps): after a collection, its scores are exactly those of a fresh world."""
    trainer = Trainer(TINY, tmp_path / 'run', tensorboard=False)
    trainer.train_cycle()
    scores = trainer.evaluate()
    config = trainer.missions['strip']
    curves = run_missions(config, ActorTeamPolicy(trainer.policy), [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + 1],
                          n_envs=2)
    assert scores['return'] == curves.rewards.sum(axis=1).mean()
    assert scores['strip/roi_entropy'] == curves.final('roi_entropy').mean()
    assert scores['strip/f1'] == curves.final('f1').mean()
    reductions = (curves.rewards - config.reward.beta) / config.reward.alpha
    assert np.all(reductions > 0)                              # every step reduced the map entropy ...
    assert abs(scores['return'] - config.reward.beta * config.budget) > 0.1  # ... and the return shows it


def test_early_stopping_on_the_windowed_metric():
    stopper = EarlyStopping('min', window=2, patience=2)
    assert [stopper.update(v) for v in (1.0, 0.8, 0.9, 0.85, 0.86)] == [False, False, False, False, True]
    # windowed means 1.0, 0.9, 0.85 (best), 0.875, 0.855: two validations without beating 0.85
    restored = EarlyStopping('min', window=2, patience=2)
    restored.load_state_dict(stopper.state_dict())
    assert restored.stale == 2 and restored.best_windowed == pytest.approx(0.85)


def test_smoke_training_improves_over_its_first_evaluation(tmp_path):
    # one torch thread: the CI machine has two cores and the env's numba kernels use them too
    trainer = Trainer(PRESETS['smoke'].replace(threads=1), tmp_path / 'smoke', tensorboard=True)
    trainer.train()
    first, later = trainer.evaluations[0], trainer.evaluations[1:]
    assert first['cycle'] == 0 and len(later) == PRESETS['smoke'].cycles // PRESETS['smoke'].eval_every
    # validation return of the greedy actor on the same 8 missions; measured margins over seeds 0-2: +0.7 to +2.7
    assert max(e['return'] for e in later) > first['return'] + 0.5
    assert min(e['roi_entropy'] for e in later) < first['roi_entropy']
    assert list((tmp_path / 'smoke' / 'tb').glob('events.out.tfevents.*'))
    assert (tmp_path / 'smoke' / 'history.csv').read_text().count('\n') == PRESETS['smoke'].cycles + 1


def test_train_cli_runs_exports_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / 'cli'
    assert train_main(['--preset', 'smoke', '--out', str(out), '--cycles', '1', '--n-envs', '2', '--eval-missions', '1',
                       '--no-progress', '--no-tensorboard', '--export', str(tmp_path / 'shipped.pt')]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['cycles'] == 1 and summary['exported'] == str(tmp_path / 'shipped.pt')
    # collection flew on one worker per usable core, at most the scenario's 2 missions (the same batches)
    assert json.loads((out / 'config.json').read_text())['train']['workers'] == min(usable_cores(), 2)
    ActorPolicy.load(tmp_path / 'shipped.pt')
    assert train_main(['--preset', 'smoke', '--out', str(tmp_path / 'bad'), '--encoder', 'pca', '--no-progress']) == 2
    assert 'encoder_path' in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        train_main(['--preset', 'smoke', '--out', str(out)])
    assert exit_info.value.code == 2
    assert train_main(['--resume', str(tmp_path / 'missing'), '--no-progress']) == 2


def test_config_round_trips_and_rejects_nonsense():
    for preset in PRESETS.values():
        assert TrainConfig.from_dict(preset.to_dict()) == preset
    with pytest.raises(ValueError, match='multiple of n_envs'):
        TrainConfig(n_envs=4, episodes_per_cycle=6, scenarios=('strip',))
    with pytest.raises(ValueError, match='eval_metric'):
        TrainConfig(eval_metric='accuracy')
    assert PRESETS['default'].eps(0) == 0.5 and PRESETS['default'].eps(10 ** 6) == pytest.approx(0.02)
    assert dataclasses.replace(PRESETS['paper']).coma.batch_size == 600
