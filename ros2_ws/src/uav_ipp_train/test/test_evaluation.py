"""Metrics on hand-made maps, and a small evaluation run end to end (CLI, table, plots)."""
import json

import numpy as np
import pytest

from uav_ipp_agent.mission import load_mission
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.metrics import covered_area, f1_score, mission_metrics, rmse, roi_entropy
from uav_ipp_sim.team_policies import make_team_policy
from uav_ipp_sim.world import held_out_seeds
from uav_ipp_train.learning import evaluate_cli
from uav_ipp_train.learning.evaluation import fly_policies, run_missions


def test_metrics_on_hand_computable_maps():
    truth = np.zeros((4, 4), dtype=np.uint8)
    truth[:, :2] = 1
    certain = np.where(truth == 1, 20.0, -20.0).astype(np.float32)   # belief equals the truth
    prior = np.zeros((4, 4), dtype=np.float32)
    interest = truth.astype(np.float32)
    assert roi_entropy(certain, interest) == pytest.approx(0.0, abs=1e-6)
    assert roi_entropy(prior, interest) == pytest.approx(1.0)
    assert f1_score(certain, truth) == pytest.approx(1.0)
    assert f1_score(prior, truth) == 0.0          # p = 0.5 is not > 0.5: nothing predicted
    assert rmse(certain, truth) == pytest.approx(0.0, abs=1e-6)
    assert rmse(prior, truth) == pytest.approx(0.5)
    half_right = certain.copy()
    half_right[:, 0] = -20.0                        # miss half the targets
    assert f1_score(half_right, truth) == pytest.approx(2 * 4 / (4 + 8))
    seen = np.zeros((4, 4), dtype=bool)
    seen[0] = True
    assert covered_area(seen) == 0.25
    assert set(mission_metrics(certain, truth, interest, seen)) == {'roi_entropy', 'f1', 'rmse', 'covered_area'}


def test_greedy_beats_random_on_entropy_and_is_deterministic():
    config = load_mission().replace(budget=6)
    seeds = held_out_seeds(4)
    greedy = run_missions(config, make_team_policy('greedy', config), seeds, n_envs=4)
    again = run_missions(config, make_team_policy('greedy', config), seeds, n_envs=2)
    rand = run_missions(config, make_team_policy('random', config), seeds, n_envs=4)
    np.testing.assert_array_equal(greedy.paths, again.paths)        # batch size does not matter
    np.testing.assert_allclose(greedy.metrics['roi_entropy'], again.metrics['roi_entropy'])
    assert greedy.final('roi_entropy').mean() < rand.final('roi_entropy').mean()
    # curves start after the first measurement and only go down for entropy
    assert np.all(np.diff(greedy.metrics['roi_entropy'], axis=1) <= 1e-9)
    assert greedy.metrics['covered_area'][:, 0].min() > 0


def test_missions_fly_the_same_in_a_given_used_world():
    """run_missions(missions=...) (the trainer validates in its collection world) gives the curves of a fresh
    world, whatever that world flew before; a world of another mission configuration is refused."""
    config = load_mission().replace(budget=5)
    seeds = held_out_seeds(5)
    greedy = make_team_policy('greedy', config)
    fresh = run_missions(config, greedy, seeds, n_envs=5)
    world = BatchedMissions(config, n_envs=2)
    run_missions(config, make_team_policy('random', config), [101, 102, 103], missions=world)   # leave it used
    reused = run_missions(config, greedy, seeds, missions=world)
    np.testing.assert_array_equal(fresh.paths, reused.paths)
    np.testing.assert_array_equal(fresh.rewards, reused.rewards)
    for name, values in fresh.metrics.items():
        np.testing.assert_array_equal(values, reused.metrics[name])
    with pytest.raises(ValueError, match='another mission configuration'):
        run_missions(config.replace(budget=4), greedy, seeds, missions=world)


def test_missions_fly_the_same_in_a_world_of_worker_processes():
    """run_missions(missions=WorkerWorld) (the trainer validates in its collection world when that is on the
    mission workers): the curves of an in-process world, bit for bit; keeping maps there is refused."""
    from uav_ipp_agent.onboard import DEFAULT_POLICY
    from uav_ipp_sim.mission_workers import MissionWorkers
    from uav_ipp_sim.team_policies import ActorTeamPolicy
    config = load_mission().replace(budget=4)
    seeds = held_out_seeds(5)
    actor = ActorTeamPolicy.load(DEFAULT_POLICY)
    in_process = run_missions(config, actor, seeds, missions=BatchedMissions(config, n_envs=3), keep_maps=0)
    with MissionWorkers([(config, 3)], workers=2) as pool:
        on_workers = run_missions(config, actor, seeds, missions=pool.world(0), keep_maps=0)
        with pytest.raises(ValueError, match='keep_maps'):
            run_missions(config, actor, seeds, missions=pool.world(0), keep_maps=1)
    np.testing.assert_array_equal(in_process.paths, on_workers.paths)
    np.testing.assert_array_equal(in_process.rewards, on_workers.rewards)
    for name, values in in_process.metrics.items():
        np.testing.assert_array_equal(values, on_workers.metrics[name])


def test_policies_flown_in_worker_processes_give_the_same_curves():
    """fly_policies with 2 worker processes == in process, mission by mission: a seeded baseline, the greedy
    planner and the shipped actor; 5 missions in worlds of 2 (a padded last chunk), maps kept across chunks."""
    from uav_ipp_agent.onboard import DEFAULT_POLICY
    config = load_mission().replace(budget=4)
    jobs = {'random': (config, 'random', ''), 'greedy': (config, 'greedy', ''),
            'coma': (config, 'coma', str(DEFAULT_POLICY))}
    seeds = held_out_seeds(5)
    done = []
    serial = fly_policies(jobs, seeds, n_envs=2, keep_maps=3)
    parallel = fly_policies(jobs, seeds, n_envs=2, keep_maps=3, workers=2, progress=done.append)
    assert sum(done) == len(jobs) * len(seeds)
    for key in jobs:
        a, b = serial[key], parallel[key]
        assert a.seeds == b.seeds == seeds
        np.testing.assert_array_equal(a.paths, b.paths)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        for name, values in a.metrics.items():
            np.testing.assert_array_equal(values, b.metrics[name])
        assert len(a.final_logodds) == len(b.final_logodds) == 3
        for x, y in zip(a.final_logodds + a.truth, b.final_logodds + b.truth):
            np.testing.assert_array_equal(x, y)


def test_evaluate_cli_writes_table_csv_and_plots(tmp_path):
    out = tmp_path / 'eval'
    code = evaluate_cli.main(['--missions', '2', '--envs', '2', '--budget', '3', '--scenarios', 'strip', 'corner',
                              '--policies', 'random', 'lawnmower', '--out', str(out), '--no-progress'])
    assert code == 0
    summary = json.loads((out / 'summary.json').read_text())
    assert {(r['scenario'], r['policy']) for r in summary['rows']} == {
        ('strip', 'random'), ('strip', 'lawnmower'), ('corner', 'random'), ('corner', 'lawnmower')}
    assert '| strip | random | 2 |' in (out / 'summary.md').read_text()
    assert len((out / 'missions.csv').read_text().splitlines()) == 1 + 4 * 2
    for name in ['curves_strip.png', 'curves_corner.png', 'map_strip_random.png', 'map_corner_lawnmower.png']:
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_evaluate_cli_rejects_bad_input(tmp_path, capsys):
    for bad in (['--missions', '0'], ['--envs', '0'], ['--envs', '-3'], ['--workers', '0'], ['--envs', 'x']):
        with pytest.raises(SystemExit) as exit_info:   # at parse time, before any mission
            evaluate_cli.main([*bad, '--out', str(tmp_path)])
        assert exit_info.value.code == 2 and f'evaluate: error: argument {bad[0]}' in capsys.readouterr().err
    assert evaluate_cli.main(['--policies', 'teleport', '--missions', '1', '--out', str(tmp_path)]) == 2
    assert 'unknown team policy' in capsys.readouterr().err


def test_evaluate_cli_flies_a_user_terrain_image(tmp_path, capsys):
    """`--scenarios image` with the PNG from render_terrain: the missions fly that terrain."""
    from uav_ipp_sim import terrain_cli
    png = tmp_path / 'terrain.png'
    assert terrain_cli.main(['--scenario', 'corner', '--seed', '4', '--out', str(png)]) == 0
    assert evaluate_cli.main(['--missions', '1', '--envs', '1', '--budget', '2', '--scenarios', 'image',
                              '--policies', 'lawnmower', '--no-progress', '--out', str(tmp_path / 'missing')]) == 2
    assert 'image_path' in capsys.readouterr().err  # no path: a clear error before any mission
    out = tmp_path / 'eval'
    assert evaluate_cli.main(['--missions', '2', '--envs', '2', '--budget', '2', '--scenarios', 'image',
                              '--set', f'scenario.image_path={png}', '--policies', 'lawnmower', '--no-progress',
                              '--out', str(out)]) == 0
    summary = json.loads((out / 'summary.json').read_text())
    assert [(r['scenario'], r['policy'], r['missions']) for r in summary['rows']] == [('image', 'lawnmower', 2)]
    assert summary['mission']['scenario']['image_path'] == str(png)
    assert evaluate_cli.main(['--missions', '1', '--set', 'scenario.no_such_key=1', '--out', str(out)]) == 2
    assert 'unknown mission key' in capsys.readouterr().err


def _curves(seeds, roi_entropy, f1):
    from uav_ipp_train.learning.evaluation import MissionCurves
    metrics = {'roi_entropy': np.array(roi_entropy, float)[:, None], 'f1': np.array(f1, float)[:, None]}
    return MissionCurves(list(seeds), metrics, np.zeros((len(seeds), 1)), np.zeros((len(seeds), 2, 1, 3)))


def test_paired_comparison_matches_a_hand_computed_t_interval():
    from uav_ipp_train.learning.evaluation import markdown_paired_table, paired_comparisons
    seeds = [1, 2, 3, 4]
    results = {('strip', 'lawnmower'): _curves(seeds, [0.8, 0.7, 0.9, 0.6], [0.5, 0.6, 0.4, 0.7]),
               ('strip', 'mine'): _curves(seeds, [0.6, 0.6, 0.6, 0.7], [0.6, 0.6, 0.6, 0.6])}
    [row] = paired_comparisons(results, baselines=('lawnmower',))
    diff = np.array([-0.2, -0.1, -0.3, 0.1])
    half = 3.182446305284263 * diff.std(ddof=1) / 2.0            # t(0.975, 3) * s / sqrt(4)
    assert (row['policy'], row['baseline'], row['missions']) == ('mine', 'lawnmower', 4)
    assert row['roi_entropy_diff'] == pytest.approx(diff.mean())
    assert row['roi_entropy_ci95'] == pytest.approx(half)
    assert row['roi_entropy_win_share'] == 0.75                  # lower entropy wins in 3 of 4 missions
    assert row['f1_diff'] == pytest.approx(0.05)
    assert row['f1_win_share'] == 0.5                            # one tie counts as not won
    assert '| strip | mine | lawnmower | -0.1250 [' in markdown_paired_table([row])
    results[('strip', 'lawnmower')] = _curves([9, 2, 3, 4], [0.8] * 4, [0.5] * 4)
    with pytest.raises(ValueError, match='different missions'):
        paired_comparisons(results, baselines=('lawnmower',))


def test_evaluate_cli_compares_a_trained_artifact_by_label(tmp_path, capsys):
    from uav_ipp_agent.onboard import DEFAULT_POLICY
    out = tmp_path / 'eval'
    code = evaluate_cli.main(['--missions', '2', '--envs', '2', '--budget', '3', '--scenarios', 'strip',
                              '--policies', 'lawnmower', f'shipped={DEFAULT_POLICY}', 'coma', '--out', str(out),
                              '--no-progress'])
    assert code == 0
    summary = json.loads((out / 'summary.json').read_text())
    rows = {r['policy']: r for r in summary['rows']}
    assert set(rows) == {'lawnmower', 'shipped', 'coma'}
    assert rows['shipped']['f1_mean'] == rows['coma']['f1_mean']     # the same artifact flies the same missions
    assert {(p['policy'], p['baseline']) for p in summary['paired']} == {('shipped', 'lawnmower'),
                                                                         ('coma', 'lawnmower')}
    assert 'Paired over the same missions' in (out / 'summary.md').read_text()
    assert (out / 'map_strip_shipped.png').exists()
    capsys.readouterr()
    for bad in ('x=', '=a.pt', 'a/b=x.pt', 'greedy=x.pt'):
        assert evaluate_cli.main(['--policies', bad, '--missions', '1', '--out', str(tmp_path)]) == 2
    assert evaluate_cli.main(['--policies', f'gone={tmp_path}/none.pt', '--missions', '1', '--out', str(tmp_path)]) == 2
    assert 'does not exist' in capsys.readouterr().err
