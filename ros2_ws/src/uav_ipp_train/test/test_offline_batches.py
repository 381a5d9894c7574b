"""Recorded episodes -> coma.EpisodeBatch: the rewards (and the other fields) the offline learner trains on are
exactly the recorded ones, in episode and step order."""
import numpy as np

from uav_ipp_agent.features import ACTOR_PLANES
from uav_ipp_train.data.episode_dataset import FORMAT_NAME, FORMAT_VERSION, Episode, episode_batch_arrays, write_episode
from uav_ipp_train.learning import train_offline_cli
from uav_ipp_train.learning.coma import ComaLearner

P = len(ACTOR_PLANES)  # actor planes per UAV

N_AGENTS, N_ACTIONS, GRID = 2, 6, (11, 11)


def synthetic_episode(episode_id, rewards, seed=0):
    """A complete episode with the shipped policy's shapes and the given (T,) team rewards."""
    rng = np.random.default_rng(seed)
    t = len(rewards)
    masks = np.ones((t, N_AGENTS, N_ACTIONS), bool)
    masks[:, :, 5] = False
    terminated = np.zeros(t, bool)
    terminated[-1] = True
    arrays = {'actions': rng.integers(0, 5, (t, N_AGENTS)).astype(np.uint8), 'action_masks': masks,
              'policy_probs': np.full((t, N_AGENTS, N_ACTIONS), np.nan, np.float32),
              'actor_inputs': rng.random((t, N_AGENTS, P, *GRID), dtype=np.float32),
              'state': rng.random((t, 5, *GRID), dtype=np.float32),
              'rewards': np.asarray(rewards, np.float32),
              'remaining_budget': np.tile(np.arange(t - 1, -1, -1, dtype=np.uint16)[:, None], (1, N_AGENTS)),
              'terminated': terminated, 'truncated': np.zeros(t, bool),
              'steps': np.arange(t, dtype=np.uint32), 'stamps': np.arange(t, dtype=np.int64)}
    meta = {'format': FORMAT_NAME, 'format_version': FORMAT_VERSION, 'episode_id': episode_id, 'run': 'rewards',
            'complete': True, 'reason': '', 'n_agents': N_AGENTS, 'n_actions': N_ACTIONS, 'has_policy_probs': False,
            'source': 'test'}
    return Episode(arrays, meta)


def test_episode_batch_arrays_keeps_the_recorded_rewards_in_episode_and_step_order():
    """Defect: the batch's rewards replaced (zeros, another episode's, steps shuffled) between the episode files
    and the learner."""
    rewards = [[1.5, -2.25, 3.0, 0.125], [-7.0, 0.5, 11.0, -0.75], [4.0, 4.5, -5.0, 9.25]]
    episodes = [synthetic_episode(k, r, seed=k) for k, r in enumerate(rewards)]
    batch = episode_batch_arrays(episodes)
    assert batch['rewards'].shape == (3, 4) and batch['rewards'].dtype == np.float32
    np.testing.assert_array_equal(batch['rewards'], np.array(rewards, np.float32))
    np.testing.assert_array_equal(batch['dones'], [[False, False, False, True]] * 3)
    np.testing.assert_array_equal(batch['actions'], np.stack([e['actions'] for e in episodes]).astype(np.int64))
    np.testing.assert_array_equal(batch['states'], np.stack([e['state'] for e in episodes]))
    reversed_batch = episode_batch_arrays(episodes[::-1])
    np.testing.assert_array_equal(reversed_batch['rewards'], np.array(rewards[::-1], np.float32))


def test_train_offline_feeds_the_learner_the_recorded_rewards(tmp_path, monkeypatch):
    """Defect: train_offline builds its EpisodeBatches with zeroed (or otherwise altered) rewards. Every batch
    the learner updates on must carry the recorded rewards, one batch per episode length."""
    rewards = {0: [2.0, -1.0, 5.5], 1: [0.25, 3.0, -4.0], 2: [8.0, -6.5]}
    dataset = tmp_path / 'episodes'
    dataset.mkdir()
    for episode_id, r in rewards.items():
        write_episode(dataset, synthetic_episode(episode_id, r, seed=episode_id))
    seen = []
    original = ComaLearner.update

    def recording_update(self, batch, eps, rng):
        seen.append((batch.rewards.copy(), batch.dones.copy()))
        return original(self, batch, eps, rng)

    monkeypatch.setattr(ComaLearner, 'update', recording_update)
    assert train_offline_cli.main(['--episodes', str(dataset), '--out', str(tmp_path / 'tuned.pt'),
                                   '--updates', '1']) == 0
    by_length = {r.shape[1]: (r, d) for r, d in seen}
    assert len(seen) == 2 and sorted(by_length) == [2, 3]
    np.testing.assert_array_equal(by_length[2][0], np.array([rewards[2]], np.float32))
    np.testing.assert_array_equal(by_length[3][0], np.array([rewards[0], rewards[1]], np.float32))
    np.testing.assert_array_equal(by_length[3][1], [[False, False, True]] * 2)
