import cv2
import numpy as np
import pytest

from uav_ipp_agent.mission import SCENARIO_NAMES, MissionConfig, MissionConfigError, ScenarioConfig
from uav_ipp_sim.terrain import SCENARIOS, field_sigma, gaussian_random_field, make_terrain

SMALL = dict(area_size=50.0, grid_size=200)


def config(**scenario):
    return MissionConfig(**SMALL, scenario=ScenarioConfig(**scenario))


def mean_chord(target, cell):
    """Mean length (m) of target runs along rows that do not touch the border."""
    runs = []
    for row in target:
        d = np.diff(np.concatenate([[0], row.astype(int), [0]]))
        start, stop = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        inner = (start > 0) & (stop < row.size)
        runs.extend((stop - start)[inner])
    return float(np.mean(runs)) * cell


@pytest.mark.parametrize('name', ['random_field', 'strip', 'corner', 'middle_strip'])
def test_deterministic_by_seed(name):
    c = config(name=name, n_secondary=2, boundary_noise=1.0)
    a, b = make_terrain(c, np.random.default_rng(7)), make_terrain(c, np.random.default_rng(7))
    np.testing.assert_array_equal(a.target, b.target)
    np.testing.assert_array_equal(a.interest, b.interest)
    other = make_terrain(c, np.random.default_rng(8))
    assert not np.array_equal(a.target, other.target) or a.info != other.info
    assert a.target.dtype == np.uint8 and a.interest.dtype == np.float32
    assert a.target.shape == (200, 200) and 0 <= a.interest.min() and a.interest.max() <= 1


def test_random_field_share_and_cluster_radius_shape_the_field():
    chords = {}
    for radius in (2.0, 6.0):
        c = MissionConfig(scenario=ScenarioConfig(name='random_field', cluster_radius=radius,
                                                  target_share=(0.5, 0.5)))
        maps = [make_terrain(c, np.random.default_rng(s)).target for s in range(4)]
        assert np.mean([m.mean() for m in maps]) == pytest.approx(0.5, abs=1e-3)
        chords[radius] = np.mean([mean_chord(m[::25], c.cell_size) for m in maps])
    # half the mean chord is the cluster radius (less at 6 m: border-touching runs are dropped)
    assert chords[2.0] / 2 == pytest.approx(2.0, rel=0.15)
    assert chords[6.0] / chords[2.0] > 2.0


def test_field_correlation_length_follows_radius():
    rng = np.random.default_rng(0)
    for radius in (2.0, 5.0):
        f = gaussian_random_field(493, 50.0, radius, rng)
        assert f.std() == pytest.approx(1.0, abs=1e-3)
        # covariance of white noise smoothed by a Gaussian of std s is exp(-d^2 / (4 s^2))
        s = field_sigma(radius)
        lag = int(round(2 * s / (50.0 / 493)))
        corr = np.mean(f[:, :-lag] * f[:, lag:])
        assert corr == pytest.approx(np.exp(-1.0), abs=0.1)


def test_shape_scenarios_with_fixed_placement():
    strip = make_terrain(config(name='strip', placement='fixed', target_share=(0.4, 0.4)),
                         np.random.default_rng(0))
    assert strip.target.shape == strip.interest.shape == (200, 200)
    assert strip.target[:, :70].all() and not strip.target[:, 90:].any()  # west 40 %
    assert strip.target.mean() == pytest.approx(0.4, abs=0.01)
    corner = make_terrain(config(name='corner', placement='fixed', target_share=(0.25, 0.25)),
                          np.random.default_rng(0))
    assert corner.target[:90, :90].all() and not corner.target[110:].any() and not corner.target[:, 110:].any()
    middle = make_terrain(config(name='middle_strip', placement='fixed', target_share=(0.2, 0.2)),
                          np.random.default_rng(0))
    assert middle.target.shape == (200, 200) and corner.target.shape == (200, 200)
    assert middle.target[:, 85:115].all() and not middle.target[:, :75].any() and not middle.target[:, 125:].any()
    share = make_terrain(config(name='strip', target_share=(0.3, 0.6)), np.random.default_rng(1)).info['share']
    assert 0.3 <= share <= 0.6


def test_secondary_regions_of_interest():
    t = make_terrain(config(name='corner', placement='fixed', target_share=(0.2, 0.2), n_secondary=3,
                            secondary_interest=0.4), np.random.default_rng(2))
    assert t.info['n_secondary'] == 3
    np.testing.assert_allclose(np.unique(t.interest), [0.0, 0.4, 1.0], rtol=1e-6)
    assert np.all(t.target[t.interest > 0] == 1) and np.all(t.target[t.interest == 0] == 0)


def test_png_loader(tmp_path):
    image = np.zeros((100, 80, 3), np.uint8)  # BGR
    image[:50, :, 2] = 255  # red top half = north
    image[:, :, 0] = 255    # blue everywhere must be ignored
    path = tmp_path / 'terrain.png'
    cv2.imwrite(str(path), image)
    t = make_terrain(config(name='image', image_path=str(path), image_threshold=0.5),
                     np.random.default_rng(0))
    assert t.target.shape == (200, 200)
    assert t.target[150:].all() and not t.target[:50].any()  # map row 0 is south
    assert t.interest[199, 0] == pytest.approx(1.0) and t.interest[0, 0] == 0.0
    grey = tmp_path / 'grey.png'
    cv2.imwrite(str(grey), np.full((10, 10), 128, np.uint8))
    g = make_terrain(config(name='image', image_path=str(grey)), np.random.default_rng(0))
    assert g.interest.mean() == pytest.approx(128 / 255, abs=1e-3) and g.target.all()


def test_png_loader_errors(tmp_path):
    with pytest.raises(MissionConfigError, match='scenario.image_path'):
        make_terrain(config(name='image', image_path=str(tmp_path / 'missing.png')), None)
    corrupt = tmp_path / 'corrupt.png'
    corrupt.write_bytes(b'\x89PNG\r\n\x1a\nnot really a png')
    with pytest.raises(ValueError, match='not a readable image'):
        make_terrain(config(name='image', image_path=str(corrupt)), None)


def test_registry_matches_mission_scenarios():
    assert set(SCENARIOS) == set(SCENARIO_NAMES)
