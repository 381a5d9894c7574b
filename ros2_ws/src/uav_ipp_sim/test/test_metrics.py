"""mission_metrics' one-pass kernel against the numpy definitions of the metrics, on flown maps, on 1 and 2
numba threads (uav_ipp_sim/metrics.py's module doc)."""
import numba
import numpy as np
import pytest

from uav_ipp_agent.mission import load_mission
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.metrics import covered_area, f1_score, mission_metrics, rmse, roi_entropy


def reference_metrics(logodds, truth, interest, seen) -> dict:
    return {'roi_entropy': roi_entropy(logodds, interest), 'f1': f1_score(logodds, truth),
            'rmse': rmse(logodds, truth), 'covered_area': covered_area(seen)}


def test_one_pass_metrics_equal_the_numpy_definitions_on_flown_maps_on_any_thread_count():
    config = load_mission()
    missions = BatchedMissions(config, 2)
    missions.reset([31, 32])
    rng = np.random.default_rng(4)
    maps = [(missions.global_logodds(0).copy(), missions.truth[0], missions.stack.interest[0], missions.seen[0].copy())]
    for _ in range(config.budget):
        masks = missions.action_masks()
        missions.step(np.argmax(rng.random(masks.shape) * masks, axis=-1))
        maps.append((missions.global_logodds(1).copy(), missions.truth[1], missions.stack.interest[1],
                     missions.seen[1].copy()))
    logodds, truth, interest, seen = maps[-1]
    maps += [(logodds.astype(np.float64), truth.astype(bool), np.zeros_like(interest), seen),  # no interest: mean H
             (np.zeros_like(logodds), truth, interest, seen)]                                # all prior
    previous = numba.get_num_threads()
    try:
        for logodds, truth, interest, seen in maps:
            expected = reference_metrics(logodds, truth, interest, seen)
            numba.set_num_threads(1)
            got = mission_metrics(logodds, truth, interest, seen)
            for name in ('roi_entropy', 'rmse'):
                assert got[name] == pytest.approx(expected[name], rel=1e-12, abs=1e-15), name
            assert got['f1'] == expected['f1'] and got['covered_area'] == expected['covered_area']
            if previous > 1:
                numba.set_num_threads(2)
                assert mission_metrics(logodds, truth, interest, seen) == got   # the same bits on 2 threads
    finally:
        numba.set_num_threads(previous)
    with pytest.raises(ValueError, match='shapes'):
        mission_metrics(logodds, truth[:-1], interest, seen)


def test_the_kernels_table_of_p_and_h_never_changes_a_row():
    """Each block of rows keeps (p, H) of the log-odds values it met (metrics._map_sums_impl): a row's sums are the
    same bits as that row summed alone, with a fresh table, on a flown map (few distinct values: mostly lookups) and
    on a random one (a new value nearly every cell: slots replaced all the time), float32 and float64."""
    from uav_ipp_sim.metrics import map_row_sums

    missions = BatchedMissions(load_mission(), 1)
    missions.reset([5])
    rng = np.random.default_rng(8)
    for _ in range(6):
        masks = missions.action_masks()
        missions.step(np.argmax(rng.random(masks.shape) * masks, axis=-1))
    truth, interest, seen = missions.truth[0], missions.stack.interest[0], missions.seen[0]
    flown = missions.global_logodds(0).copy()
    random = rng.uniform(-9.21, 9.21, flown.shape).astype(np.float32)
    assert len(np.unique(flown)) < 1000 < len(np.unique(random))
    for logodds in (flown, random, random.astype(np.float64)):
        rows = map_row_sums(logodds, truth, interest, seen)
        for r in rng.choice(logodds.shape[0], 12, replace=False):
            alone = map_row_sums(logodds[r:r + 1], truth[r:r + 1], interest[r:r + 1], seen[r:r + 1])[0]
            np.testing.assert_array_equal(rows[r], alone)
