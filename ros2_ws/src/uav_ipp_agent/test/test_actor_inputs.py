"""What the actor reads: the lookahead planes for a lookahead policy, planes 0-6 only for a policy
trained before they existed (artifacts without the 'lookahead' entry still load and decide the same);
and that deciding without torch (`actor_inference`) computes what the torch network computes."""
import numpy as np
import pytest
import torch

from uav_ipp_agent.actor import (
    POLICY_FORMAT_VERSION,
    ActorArchitecture,
    ActorInputSpec,
    ActorNetwork,
    ActorPolicy,
    actor_inputs,
    bounded_policy,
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


# ---- deciding without torch -------------------------------------------------------------------------

def _positions(rng, n):
    """Egocentric position planes of UAVs anywhere on the grid, the window -1 off the area (features)."""
    planes = np.zeros((n, 11, 11), np.float32)
    for b in range(n):
        ix, iy = rng.integers(0, 11, 2)
        rows, cols = np.arange(11) + iy - 5, np.arange(11) + ix - 5
        inside = ((rows >= 0) & (rows < 11))[:, None] & ((cols >= 0) & (cols < 11))[None, :]
        planes[b] = np.where(inside, 0.0, -1.0)
        planes[b, 5, 5] = rng.integers(1, 4) / 3
    return planes


class _FakeEncoder:
    def __init__(self, kind, shape):
        self.kind, self.output_shape = kind, shape


@pytest.mark.parametrize('kind,shape,egocentric,lookahead', [
    ('none', (), True, True), ('none', (), False, False), ('pca', (4, 11, 11), True, True), ('ae', (64,), True, False)])
def test_torch_free_decisions_compute_what_the_torch_network_computes(kind, shape, egocentric, lookahead):
    torch.manual_seed(3)
    encoder = None if kind == 'none' else _FakeEncoder(kind, shape)
    spec = ActorInputSpec.for_encoder(encoder, lookahead=lookahead)
    network = ActorNetwork(spec, ActorArchitecture(conv_channels=(8, 16, 8), conv_strides=(1, 2, 1),
                                                   hidden=(32, 16), egocentric=egocentric)).eval()
    policy = ActorPolicy(network, encoder)
    rng = np.random.default_rng(4)
    for n in (1, 9):
        planes = _planes(rng, n)
        planes[:, 2] = _positions(rng, n)
        features = None if kind == 'none' else rng.normal(size=(n, *shape)).astype(np.float32)
        masks = rng.random((n, 6)) < 0.7
        masks[0] = False                                    # a boxed-in UAV: the policy treats all as allowed
        with torch.no_grad():
            logits = network(*actor_inputs(spec, planes, features))
            for eps in (0.0, 0.2):
                expected = bounded_policy(logits, masks, eps).double().numpy()
                np.testing.assert_allclose(policy.probabilities(planes, masks, features, eps), expected,
                                           rtol=2e-5, atol=1e-7)
        np.testing.assert_array_equal(policy.act(planes, masks, features), expected.argmax(axis=1))


def test_torch_free_decisions_follow_every_weight_update():
    torch.manual_seed(5)
    network = ActorNetwork(ActorInputSpec(lookahead=True))
    policy = ActorPolicy(network)
    rng = np.random.default_rng(6)
    planes, masks = _planes(rng, 4), np.ones((4, 6), bool)
    before = policy.probabilities(planes, masks)
    optimizer = torch.optim.SGD(network.parameters(), lr=0.5)
    loss = network(*actor_inputs(network.spec, planes)).pow(2).sum()
    loss.backward()
    optimizer.step()                                      # in place, as the learner updates the actor
    after = policy.probabilities(planes, masks)
    assert not np.allclose(before, after)
    with torch.no_grad():
        expected = bounded_policy(network(*actor_inputs(network.spec, planes)), masks, 0.0).double().numpy()
    np.testing.assert_allclose(after, expected, rtol=2e-5, atol=1e-7)
    network.load_state_dict(ActorNetwork(ActorInputSpec(lookahead=True)).state_dict())
    with torch.no_grad():
        expected = bounded_policy(network(*actor_inputs(network.spec, planes)), masks, 0.0).double().numpy()
    np.testing.assert_allclose(policy.probabilities(planes, masks), expected, rtol=2e-5, atol=1e-7)
