"""train_offline: COMA fine-tuning from recorded episode files; the result is a policy agents can load."""
import pathlib
import sys

import numpy as np
import torch

from uav_ipp_agent.actor import ActorPolicy
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.onboard import DEFAULT_POLICY
from uav_ipp_train.data.episode_dataset import EpisodeAssembler, write_episode
from uav_ipp_train.learning import train_offline_cli

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[4] / 'tests' / 'ros_processes'))
from publish_transitions import mission_transitions  # noqa: E402  (real in-process missions as Transition msgs)

from uav_ipp_agent.features import ACTOR_PLANES

P = len(ACTOR_PLANES)  # actor planes per UAV


def test_offline_updates_from_episode_files_write_a_loadable_changed_policy(tmp_path):
    config = MissionConfig(n_agents=4, budget=4)
    assembler = EpisodeAssembler(run='offline-test')
    dataset = tmp_path / 'episodes'
    for episode_id, seed in enumerate((10, 11, 12)):
        msgs, _ = mission_transitions(config, episode_id, seed, config.budget)
        for msg in msgs:
            for episode in assembler.add(msg):
                write_episode(dataset, episode)
    assert len(list(dataset.glob('*.npz'))) == 3
    out = tmp_path / 'tuned.pt'
    assert train_offline_cli.main(['--episodes', str(dataset), '--out', str(out), '--updates', '2']) == 0
    tuned, shipped = ActorPolicy.load(out), ActorPolicy.load(DEFAULT_POLICY)
    assert tuned.info['offline']['episodes'] == 3
    changed = [not torch.equal(a, b) for a, b in zip(tuned.network.state_dict().values(),
                                                   shipped.network.state_dict().values())]
    assert any(changed)
    planes = np.zeros((2, P, 11, 11), np.float32)
    masks = np.ones((2, 6), bool)
    assert tuned.act(planes, masks).shape == (2,)


def test_no_episodes_is_a_clear_error(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    assert train_offline_cli.main(['--episodes', str(tmp_path / 'empty'), '--out', str(tmp_path / 'x.pt')]) == 2
    assert 'no complete episodes' in capsys.readouterr().err
