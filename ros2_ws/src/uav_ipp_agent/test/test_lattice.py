import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_ipp_agent.lattice import (
    ACTION_DELTAS,
    DOWN,
    EAST,
    HOLD,
    NORTH,
    SOUTH,
    UP,
    WEST,
    Budget,
    Lattice,
    action_mask,
    apply_action,
    bounds_mask,
    resolve_moves,
    sample_start_nodes,
    team_action_masks,
)
from uav_ipp_agent.mission import MissionConfig

CONFIG = MissionConfig()
LATTICE = Lattice.from_config(CONFIG)


def test_geometry_and_indexing():
    assert LATTICE.shape == (11, 11, 3) and LATTICE.n_nodes == 363
    assert LATTICE.position([2, 3, 1]).tolist() == [10.0, 15.0, 10.0]
    nodes = LATTICE.all_nodes()
    np.testing.assert_array_equal(LATTICE.node_index(nodes), np.arange(363))
    assert LATTICE.contains(nodes).all()
    assert not LATTICE.contains([[11, 0, 0], [0, -1, 0], [0, 0, 3]]).any()


def test_action_numbering_follows_conventions():
    start = np.array([5, 5, 1])
    assert apply_action(start, EAST).tolist() == [6, 5, 1]
    assert apply_action(start, SOUTH).tolist() == [5, 4, 1]
    assert apply_action(start, WEST).tolist() == [4, 5, 1]
    assert apply_action(start, NORTH).tolist() == [5, 6, 1]
    assert apply_action(start, UP).tolist() == [5, 5, 2]
    assert apply_action(start, DOWN).tolist() == [5, 5, 0]
    assert apply_action(start, HOLD).tolist() == [5, 5, 1]


def test_bounds_mask_at_a_low_corner():
    assert bounds_mask(LATTICE, [0, 0, 0]).tolist() == [True, False, False, True, True, False]
    assert bounds_mask(LATTICE, [10, 10, 2]).tolist() == [False, True, True, False, False, True]
    assert action_mask(LATTICE, [0, 0, 0], [[1, 0, 0]]).tolist() == [False, False, False, True, True, False]


def test_team_masks_block_occupied_nodes_and_honour_knowledge():
    nodes = np.array([[5, 5, 1], [6, 5, 1], [5, 6, 1]])
    masks = team_action_masks(LATTICE, nodes)
    assert not masks[0, EAST] and not masks[0, NORTH] and masks[0, WEST]
    assert not masks[1, WEST] and not masks[2, SOUTH]
    known = np.ones((3, 3), bool)
    known[0, 1] = False  # UAV 0 does not know where UAV 1 is
    assert team_action_masks(LATTICE, nodes, known)[0, EAST]


def test_resolution_in_agent_order():
    nodes = np.array([[4, 5, 1], [6, 5, 1]])
    executed, nxt = resolve_moves(LATTICE, nodes, [EAST, WEST])  # both into (5, 5, 1)
    assert executed[0] == EAST and executed[1] != WEST
    assert nxt[0].tolist() == [5, 5, 1] and nxt[1].tolist() != [5, 5, 1]
    # a boxed-in UAV holds: corner at top, teammates on its only three neighbours
    nodes = np.array([[0, 0, 2], [1, 0, 2], [0, 1, 2], [0, 0, 1]])
    executed, nxt = resolve_moves(LATTICE, nodes, [EAST, EAST, NORTH, DOWN])
    assert executed[0] == HOLD and nxt[0].tolist() == [0, 0, 2]


@st.composite
def team(draw):
    n = draw(st.integers(1, 6))
    batch = draw(st.integers(1, 3))
    flat = [draw(st.lists(st.integers(0, LATTICE.n_nodes - 1), min_size=n, max_size=n, unique=True))
            for _ in range(batch)]
    actions = draw(st.lists(st.integers(-1, 6), min_size=n * batch, max_size=n * batch))
    return LATTICE.node_at(np.array(flat)), np.array(actions).reshape(batch, n)


@settings(max_examples=200, deadline=None)
@given(team())
def test_masks_and_resolution_never_leave_the_area_or_collide(data):
    nodes, actions = data
    masks = team_action_masks(LATTICE, nodes)
    dest = nodes[..., None, :] + ACTION_DELTAS
    assert LATTICE.contains(dest[masks]).all()
    executed, nxt = resolve_moves(LATTICE, nodes, actions, masks)
    assert LATTICE.contains(nxt).all()
    n = nodes.shape[1]
    for b in range(nodes.shape[0]):
        assert len({tuple(v) for v in nxt[b]}) == n  # no shared node
        for i in range(n):
            for j in range(n):
                if i != j:  # no head-on swap
                    assert not (np.array_equal(nxt[b, i], nodes[b, j]) and np.array_equal(nxt[b, j], nodes[b, i]))
            a = actions[b, i]
            if 0 <= a < 6 and masks[b, i, a] and executed[b, i] != a:
                # only replaced because an earlier agent claimed that node
                assert any(np.array_equal(nodes[b, i] + ACTION_DELTAS[a], nxt[b, j]) for j in range(i))
            if executed[b, i] != HOLD:
                assert masks[b, i, executed[b, i]]


def test_start_nodes():
    a = sample_start_nodes(CONFIG, np.random.default_rng(3))
    b = sample_start_nodes(CONFIG, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (4, 3) and len({tuple(v) for v in a}) == 4 and LATTICE.contains(a).all()
    fixed = CONFIG.replace(start_policy='fixed', n_agents=2, start_nodes=(0, 0, 0, 10, 10, 2))
    assert sample_start_nodes(fixed, None).tolist() == [[0, 0, 0], [10, 10, 2]]


def test_budget():
    budget = Budget(CONFIG.budget)
    for _ in range(CONFIG.budget):
        budget.spend()
    assert budget.exhausted and budget.remaining == 0
    with pytest.raises(ValueError, match='budget exhausted'):
        budget.spend()
