"""Training and flying with learned ADR encoders: the policy carries its encoder, by hash."""
import numpy as np
import pytest

from uav_ipp_agent.actor import (
    ActorArchitecture,
    ActorInputSpec,
    ActorNetwork,
    ActorPolicy,
    PolicyArtifactError,
    encoder_file_for,
    file_sha256,
)
from uav_ipp_agent.encoders import AutoEncoderMapEncoder, ConvAutoEncoder, PCAEncoder
from uav_ipp_agent.features import ACTOR_PLANES
from uav_ipp_sim.team_policies import ActorTeamPolicy, encoded_map_features
from uav_ipp_train.learning.coma import ComaConfig
from uav_ipp_train.learning.critic import CriticArchitecture
from uav_ipp_train.learning.training import CheckpointError, TrainConfig, Trainer, without_timings

P = len(ACTOR_PLANES)  # actor planes per UAV

MAP_SHAPE = (4, 493, 493)
TINY = TrainConfig(preset='test', scenarios=('strip',), n_envs=2, episodes_per_cycle=2, cycles=1,
                   coma=ComaConfig(data_passes=1, batch_size=56),
                   actor=ActorArchitecture(conv_channels=(8,), conv_strides=(2,), hidden=(16,)),
                   critic=CriticArchitecture(conv_channels=(8,), conv_strides=(2,), hidden=(16,)),
                   eval_every=1, eval_missions=2, checkpoint_every=1, threads=1)


def pca_artifact(path, seed=0):
    rng = np.random.default_rng(seed)
    components = np.stack([np.linalg.qr(rng.normal(size=(32 * 32, 121)))[0].T for _ in range(MAP_SHAPE[0])])
    return PCAEncoder(MAP_SHAPE, components, np.full((MAP_SHAPE[0], 32 * 32), 0.5, np.float32)).save(path)


def test_pca_policy_trains_exports_and_flies_with_its_encoder(tmp_path):
    encoder = pca_artifact(tmp_path / 'pca.npz')
    trainer = Trainer(TINY.replace(cycles=1, encoder='pca', encoder_path=str(encoder)), tmp_path / 'run',
                      tensorboard=False)
    trainer.train()
    policy_path = tmp_path / 'run' / 'last_policy.pt'
    assert encoder_file_for(policy_path).is_file()
    policy = ActorPolicy.load(policy_path)
    assert policy.uses_map_channels and policy.spec.encoder_output_shape == (4, 11, 11)

    missions = trainer.groups[0][1]
    missions.reset([3, 4])
    features = encoded_map_features(missions, policy, chunk=3)        # chunking must not change anything
    one_by_one = np.stack([[policy.encode_maps(missions.map_channels(e, i)[None])[0] for i in range(4)]
                           for e in range(2)])
    np.testing.assert_allclose(features, one_by_one, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(ActorTeamPolicy(policy)(missions), ActorTeamPolicy(trainer.policy)(missions))

    planes = missions.actor_observations().reshape(-1, P, 11, 11)
    with pytest.raises(ValueError, match='map features'):
        policy.act(planes, missions.action_masks().reshape(-1, 6))

    pca_artifact(tmp_path / 'other.npz', seed=1)
    with pytest.raises(PolicyArtifactError, match='not the one'):
        ActorPolicy.load(policy_path, encoder_path=tmp_path / 'other.npz')
    encoder_file_for(policy_path).unlink()
    with pytest.raises(PolicyArtifactError, match='does not exist'):
        ActorPolicy.load(policy_path)


def test_a_reused_run_folder_never_mixes_two_encoders(tmp_path):
    """No checkpoint yet: the new run's encoder replaces the old copy. A checkpoint: another encoder is refused,
    and resuming flies the run's own copy whatever became of the source."""
    first, second = pca_artifact(tmp_path / 'first.npz'), pca_artifact(tmp_path / 'second.npz', seed=1)
    config = TINY.replace(encoder='pca', encoder_path=str(first))
    run = tmp_path / 'run'
    assert Trainer(config, run, tensorboard=False).encoder_sha256 == file_sha256(first)
    trainer = Trainer(config.replace(encoder_path=str(second)), run, tensorboard=False)   # no checkpoint yet
    assert trainer.encoder_sha256 == file_sha256(second) == file_sha256(run / 'encoder.npz')
    trainer.save_checkpoint()
    with pytest.raises(CheckpointError, match='trained with another encoder than .*first.npz'):
        Trainer(config, run, tensorboard=False)
    assert file_sha256(run / 'encoder.npz') == file_sha256(second)            # the run's copy is untouched
    assert Trainer(config.replace(encoder_path=str(second)), run, tensorboard=False).encoder_sha256 == \
        file_sha256(second)                                                      # the same encoder: fine
    pca_artifact(second, seed=2)                                                 # the source changed since
    assert Trainer.resume(run, tensorboard=False).encoder_sha256 == trainer.encoder_sha256


@pytest.mark.parametrize('encoder', ['none', 'pca'])
def test_collection_in_worker_processes_trains_the_same_run(tmp_path, encoder):
    """workers=2 steps the collection missions in two processes (uav_ipp_sim.mission_workers): the same batches,
    so the same networks, history and validations (flown on the workers too) as in process; two scenarios, one
    mission in one of them. With pca the encoder inputs come through the workers' shared buffer (32 x 32)."""
    import torch
    config = TINY.replace(scenarios=('strip', 'corner'), n_envs=3, episodes_per_cycle=3)
    if encoder == 'pca':
        config = config.replace(encoder='pca', encoder_path=str(pca_artifact(tmp_path / 'pca.npz')))
    in_process = Trainer(config, tmp_path / 'in_process', tensorboard=False)
    in_process.train()
    workers = Trainer(config.replace(workers=2), tmp_path / 'workers', tensorboard=False)
    try:
        # the buffer holds the encoder inputs: no pickling per step
        assert ('encoder_inputs' in workers.groups[0][1]._outputs) == (encoder == 'pca')
        workers.train()
    finally:
        workers.close()
    for name, tensor in in_process.learner.state_dict()['actor'].items():
        assert torch.equal(tensor, workers.learner.actor.state_dict()[name]), name
    assert without_timings(in_process.history) == without_timings(workers.history)
    assert in_process.evaluations == workers.evaluations


def test_vector_encoder_joins_the_head_and_shapes_are_checked(tmp_path):
    ae = AutoEncoderMapEncoder('ae', MAP_SHAPE, ConvAutoEncoder(4))
    spec = ActorInputSpec.for_encoder(ae)
    assert spec.vector_dim == 64 and spec.spatial_channels == 3
    policy = ActorPolicy(ActorNetwork(spec), ae)
    rng = np.random.default_rng(0)
    planes = rng.random((3, P, 11, 11), dtype=np.float32)
    features = policy.encode_maps(rng.random((3, *MAP_SHAPE), dtype=np.float32))
    masks = np.ones((3, 6), bool)
    masks[:, 4] = False
    probs = policy.probabilities(planes, masks, features)
    np.testing.assert_allclose(probs.sum(1), 1.0)
    assert np.all(probs[:, 4] == 0)
    with pytest.raises(ValueError, match='map features must be'):
        policy.act(planes, masks, features[:2])
    with pytest.raises(ValueError, match='expects a'):
        ActorPolicy(ActorNetwork(spec), None)
