import math
import os

import pytest
import yaml

from uav_ipp_agent.mission import MissionConfig, MissionConfigError, apply_overrides, load_mission

CONFIG_FILE = os.path.join(os.path.dirname(__file__), '..', 'config', 'mission.yaml')


def test_shipped_file_is_ros_form_and_equals_defaults():
    with open(CONFIG_FILE) as f:
        raw = yaml.safe_load(f)
    assert 'ros__parameters' in raw['/**']
    assert load_mission(CONFIG_FILE) == MissionConfig()


def test_all_accepted_forms_round_trip():
    config = MissionConfig(budget=7, camera=MissionConfig().camera.__class__(fov_deg=50.0))
    assert load_mission(config.to_dict()) == config
    assert load_mission({'mission': config.to_dict()}) == config
    assert load_mission(config.to_ros_parameters()) == config
    assert load_mission(config.to_flat_dict()) == config


def test_yaml_file_round_trip(tmp_path):
    config = MissionConfig(seed=3, start_policy='fixed', n_agents=2, start_nodes=(0, 0, 0, 10, 10, 2))
    path = tmp_path / 'm.yaml'
    path.write_text(yaml.safe_dump(config.to_ros_parameters()))
    loaded = load_mission(str(path))
    assert loaded == config
    assert loaded.start_nodes_array() == ((0, 0, 0), (10, 10, 2))


def test_derived_quantities():
    c = MissionConfig()
    assert c.cell_size == pytest.approx(50 / 493)
    assert c.lattice_shape == (11, 11, 3)
    assert c.n_lattice_nodes == 363
    sides = [c.footprint_side(h) for h in c.altitudes]
    assert sides == pytest.approx([5.7735, 11.547, 17.3205], abs=1e-3)
    assert c.accuracy_at_level(0) == 0.98


def test_partial_mapping_keeps_defaults():
    c = load_mission({'budget': 20, 'scenario': {'name': 'corner'}})
    assert c.budget == 20 and c.scenario.name == 'corner' and c.grid_size == 493


@pytest.mark.parametrize('data, key', [
    ({'budgett': 3}, 'budgett'),
    ({'camera': {'fovv': 3}}, 'camera.fovv'),
    ({'area_size': -5.0}, 'area_size'),
    ({'grid_size': 0}, 'grid_size'),
    ({'lattice_spacing': 7.0}, 'lattice_spacing'),
    ({'camera': {'accuracy': [0.98, 0.4, 0.625]}}, 'camera.accuracy[1]'),
    ({'camera': {'accuracy': [0.98, 0.75, 1.2]}}, 'camera.accuracy[2]'),
    ({'camera': {'accuracy': [0.98, 0.75]}}, 'camera.accuracy'),
    ({'altitudes': [5.0, 12.0, 15.0]}, 'altitudes[1]'),
    ({'altitudes': [10.0, 5.0, 15.0]}, 'altitudes[1]'),
    ({'altitudes': [-5.0, 10.0, 15.0]}, 'altitudes[0]'),
    ({'budget': 0}, 'budget'),
    ({'budget': 'ten'}, 'budget'),
    ({'budget': True}, 'budget'),
    ({'budget': 2.5}, 'budget'),
    ({'n_agents': 0}, 'n_agents'),
    ({'comms': {'range': -1.0}}, 'comms.range'),
    ({'comms': {'failure_rate': 1.5}}, 'comms.failure_rate'),
    ({'belief': {'prior': 1.0}}, 'belief.prior'),
    ({'belief': {'logodds_clip': 0.0}}, 'belief.logodds_clip'),
    ({'scenario': {'name': 'volcano'}}, 'scenario.name'),
    ({'scenario': {'target_share': [0.6, 0.3]}}, 'scenario.target_share'),
    ({'scenario': {'target_share': [0.3]}}, 'scenario.target_share'),
    ({'scenario': {'name': 'image'}}, 'scenario.image_path'),
    ({'scenario': {'cluster_radius': 0.0}}, 'scenario.cluster_radius'),
    ({'start_policy': 'fixed', 'n_agents': 1, 'start_nodes': [0, 0]}, 'start_nodes'),
    ({'start_policy': 'fixed', 'n_agents': 1, 'start_nodes': [0, 11, 0]}, 'start_nodes[0]'),
    ({'start_policy': 'fixed', 'n_agents': 2, 'start_nodes': [1, 1, 1, 1, 1, 1]}, 'start_nodes'),
    ({'camera': 5}, 'camera'),
])
def test_invalid_values_name_the_key(data, key):
    with pytest.raises(MissionConfigError) as err:
        load_mission(data)
    assert str(err.value).startswith(key + ':'), str(err.value)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(MissionConfigError, match='nope.yaml'):
        load_mission(str(tmp_path / 'nope.yaml'))


def test_replace_validates():
    with pytest.raises(MissionConfigError, match='^budget'):
        MissionConfig().replace(budget=-1)
    assert math.isclose(MissionConfig().replace(area_size=100.0).cell_size, 100 / 493)


@pytest.mark.parametrize('override, key', [
    ('budget=70000', 'budget'), ('seed=100000000000000000000', 'seed'), ('grid_size=5', 'grid_size'),
    ('grid_size=100000', 'grid_size'), ('n_agents=70000', 'n_agents'),
])
def test_values_beyond_what_the_nodes_and_messages_carry_are_refused(override, key):
    """Bounds from the message field widths (uint16 budgets and ids, uint64 seed) and a planning grid that
    needs a cell per block: refused at validation, naming the key, instead of crashing a node later."""
    with pytest.raises(MissionConfigError, match=key):
        apply_overrides(load_mission(None), [override])


def test_an_image_terrain_must_exist_and_be_an_image_sized_file(tmp_path):
    with pytest.raises(MissionConfigError, match='no such file'):
        apply_overrides(load_mission(None), ['scenario.name=image', f'scenario.image_path={tmp_path / "x.png"}'])
    empty = tmp_path / 'empty.png'
    empty.write_bytes(b'')
    with pytest.raises(MissionConfigError, match='bytes'):
        apply_overrides(load_mission(None), ['scenario.name=image', f'scenario.image_path={empty}'])
