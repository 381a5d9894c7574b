"""What the actor reads: the lookahead planes for a lookahead policy, planes 0-6 only for a policy
trained before they existed (artifacts without the 'lookahead' entry still load and decide the same)."""
import numpy as np
import torch

from uav_ipp_agent.actor import (
    POLICY_FORMAT_VERSION,
    ActorInputSpec,
    ActorNetwork,
    ActorPolicy,
    read_policy_artifact,
    save_policy,
    state_dict_sha256,
)
from uav_ipp_agent.features import ACTOR_PLANES, LOOKAHEAD_PLANES


def _planes(rng, n=5):
    planes = rng.random((n, len(ACTOR_PLANES), 11, 11), dtype=np.float32)
    planes[:, 2] = 0.0
    planes[:, 2, 5, 5] = 0.5  # a UAV in the middle of the area
    planes[:, LOOKAHEAD_PLANES] = rng.random((n, 6, 1, 1), dtype=np.float32)
    return planes


def test_a_legacy_artifact_loads_and_ignores_the_lookahead_planes(tmp_path):
    torch.manual_seed(0)
    path = save_policy(tmp_path / 'legacy.pt', ActorNetwork(ActorInputSpec()))
    artifact = read_policy_artifact(path)
    del artifact['input']['lookahead']              # as written before the lookahead planes existed
    assert artifact['format_version'] == POLICY_FORMAT_VERSION
    artifact['weights_sha256'] = state_dict_sha256(artifact['state_dict'])
    torch.save(artifact, path)
    policy = ActorPolicy.load(path)
    assert not policy.spec.lookahead
    rng = np.random.default_rng(0)
    planes, masks = _planes(rng), np.ones((5, 6), bool)
    other = planes.copy()
    other[:, LOOKAHEAD_PLANES] = rng.random((5, 6, 1, 1), dtype=np.float32)
    np.testing.assert_array_equal(policy.probabilities(planes, masks), policy.probabilities(other, masks))


def test_a_lookahead_policy_reads_the_move_gains_and_round_trips(tmp_path):
    torch.manual_seed(0)
    network = ActorNetwork(ActorInputSpec(lookahead=True))
    with torch.no_grad():
        network.lookahead_scale.fill_(50.0)         # dominated by the gains: it flies greedy on them
    policy = ActorPolicy.load(save_policy(tmp_path / 'lookahead.pt', network))
    assert policy.spec.lookahead
    rng = np.random.default_rng(1)
    planes, masks = _planes(rng), np.ones((5, 6), bool)
    masks[:, 3] = False
    gains = planes[:, LOOKAHEAD_PLANES, 0, 0]
    np.testing.assert_array_equal(policy.act(planes, masks), np.where(masks, gains, -1).argmax(axis=1))
    np.testing.assert_allclose(policy.probabilities(planes, masks),
                               ActorPolicy(network).probabilities(planes, masks), rtol=1e-6)
