"""Replacing a policy and its encoder artifact is crash-safe as a pair (actor.save_policy, atomic_files' module doc):
an interruption at any rename leaves the old pair or the new one, and either loads. The crash is simulated by making
one `os.replace` of the save fail (what a kill between two renames leaves on disk)."""
import os

import numpy as np
import pytest
import torch

from uav_ipp_agent.actor import ActorInputSpec, ActorNetwork, ActorPolicy, encoder_file_for, save_policy
from uav_ipp_agent.encoders import PCAEncoder


def pca_policy(tmp_path, seed):
    """A seeded PCA encoder artifact and an actor reading its (4, 11, 11) features."""
    rng = np.random.default_rng(seed)
    shape = (4, 64, 64)
    basis = np.linalg.qr(rng.normal(size=(32 * 32, 121)))[0].T.astype(np.float32)
    encoder = PCAEncoder(shape, np.stack([basis] * 4), np.full((4, 32 * 32), 0.3, np.float32), 32)
    encoder_path = encoder.save(tmp_path / f'pca{seed}.npz')
    torch.manual_seed(seed)
    return ActorNetwork(ActorInputSpec.for_encoder(encoder)), encoder_path


def weights(network) -> np.ndarray:
    return np.concatenate([p.detach().numpy().ravel() for p in network.parameters()])


def pending_files(folder):
    return sorted(name for name in os.listdir(folder) if name.endswith('.pending'))


@pytest.mark.parametrize('crash_at', [1, 2, 3])
def test_a_crash_while_replacing_a_policy_and_its_encoder_leaves_a_pair_that_loads(tmp_path, monkeypatch,
                                                                                   crash_on_replace, crash_at):
    old_network, old_encoder = pca_policy(tmp_path, 0)
    new_network, new_encoder = pca_policy(tmp_path, 1)
    target = tmp_path / 'export' / 'policy.pt'
    save_policy(target, old_network, old_encoder)
    crash_on_replace(crash_at)
    with pytest.raises(OSError, match='simulated crash'):
        save_policy(target, new_network, new_encoder)
    monkeypatch.undo()

    loaded = ActorPolicy.load(target)          # never "not the one it was trained with"
    committed = crash_at >= 3                  # renames: new encoder's pending file, the policy (commit), encoder
    expected_network, expected_encoder = (new_network, new_encoder) if committed else (old_network, old_encoder)
    np.testing.assert_array_equal(weights(loaded.network), weights(expected_network))
    assert open(loaded.encoder_path, 'rb').read() == expected_encoder.read_bytes()
    # the load completed the interrupted save: the encoder beside the policy is its own again, nothing pending
    assert encoder_file_for(target).read_bytes() == expected_encoder.read_bytes()
    assert ActorPolicy.load(target, encoder_path=encoder_file_for(target)).encoder is not None
    if committed:
        assert pending_files(target.parent) == []


def test_a_clean_replacement_leaves_just_the_new_pair(tmp_path):
    old_network, old_encoder = pca_policy(tmp_path, 0)
    new_network, new_encoder = pca_policy(tmp_path, 1)
    target = tmp_path / 'policy.pt'
    save_policy(target, old_network, old_encoder)
    save_policy(target, new_network, new_encoder)
    loaded = ActorPolicy.load(target)
    np.testing.assert_array_equal(weights(loaded.network), weights(new_network))
    assert encoder_file_for(target).read_bytes() == new_encoder.read_bytes() and pending_files(tmp_path) == []
    save_policy(target, new_network, encoder_file_for(target))   # re-exporting beside itself: the encoder stays
    assert ActorPolicy.load(target).encoder_path == str(encoder_file_for(target))
