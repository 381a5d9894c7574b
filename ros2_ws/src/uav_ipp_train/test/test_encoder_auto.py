"""train --encoder auto: the scenarios' complexity is measured on held-out missions, the documented rule picks the
encoder, the trainer flies it, and the choice with its evidence is recorded in the run and every exported policy."""
import json
import shutil

import numpy as np
import pytest

from uav_ipp_agent.actor import ActorPolicy
from uav_ipp_agent.encoders import ENCODER_KINDS
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_train.adr.encoder_auto import CHOICE_FILE, choose_training_encoder
from uav_ipp_train.adr.encoder_selection import ENCODER_COST_ORDER, SelectionRule, select_encoder
from uav_ipp_train.learning import experiments_cli, train_cli
from uav_ipp_train.learning.training import PRESETS, TRAIN_ENCODER_CHOICES, Trainer


def test_every_list_of_encoder_kinds_is_the_encoders_own():
    assert sorted(ENCODER_COST_ORDER) == sorted(ENCODER_KINDS)
    assert TRAIN_ENCODER_CHOICES == ENCODER_KINDS + ('auto',)
    for parser, flag in ((train_cli.build_parser(), '--encoder'), (experiments_cli.build_parser(), '--encoders')):
        action = next(a for a in parser._actions if flag in a.option_strings)
        assert tuple(action.choices) == (TRAIN_ENCODER_CHOICES if flag == '--encoder' else ENCODER_KINDS)


def small_mission():
    return MissionConfig(n_agents=2, budget=6)


@pytest.fixture(scope='module')
def chosen(tmp_path_factory):
    folder = tmp_path_factory.mktemp('auto')
    return folder, choose_training_encoder(small_mission(), ('strip',), folder, n_missions=32, maps_per_mission=8)


def test_auto_measures_chooses_by_the_rule_and_records_the_evidence(chosen):
    tmp_path, choice = chosen
    record = json.loads((tmp_path / CHOICE_FILE).read_text())
    assert record['kind'] == choice.kind and record['n_fit_maps'] == record['n_heldout_maps'] == 128
    numbers = record['choice']['complexity']
    assert 0 < numbers['explained_variance_at_k'] <= 1 and numbers['none_heldout_mse'] > 0
    # the recorded choice is what the rule gives for the recorded numbers
    from uav_ipp_train.adr.encoder_selection import ScenarioComplexity
    again = select_encoder(ScenarioComplexity(**numbers), SelectionRule(**record['choice']['rule']))
    assert again.kind == choice.kind
    assert (choice.encoder_path == '') == (choice.kind == 'none')
    reused = choose_training_encoder(small_mission(), ('strip',), tmp_path)   # a resumed run chooses nothing anew
    assert reused.record == record


def test_the_trainer_flies_the_auto_choice_and_exports_it(tmp_path, chosen):
    for name in (CHOICE_FILE, 'encoder_auto.npz'):   # the measured choice, as a resumed auto run finds it
        if (chosen[0] / name).exists():
            shutil.copy(chosen[0] / name, tmp_path / name)
    config = PRESETS['smoke'].replace(encoder='auto', n_envs=2, episodes_per_cycle=2, cycles=1, eval_missions=2,
                                      scenarios=('strip',))
    trainer = Trainer(config, tmp_path, tensorboard=False, mission=small_mission())
    chosen = trainer.encoder_choice['kind']
    assert trainer.config.encoder == chosen and trainer.policy.spec.encoder_kind == chosen
    trainer.train_cycle()
    exported = trainer.export_policy(tmp_path / 'exported.pt', {})
    policy = ActorPolicy.load(exported)
    assert policy.info['encoder_choice']['kind'] == chosen
    assert policy.info['encoder_choice']['choice']['reason']
    assert np.isfinite(policy.info['encoder_choice']['choice']['complexity']['pca_heldout_mse'])
