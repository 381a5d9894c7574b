"""OnboardAgent (lock-step mode): the exact edges of the packet window. A (sender, sequence) key fused in a round
is remembered for the two rounds after it (`_forget_old_rounds`: keep = step - 2), a packet stamped before the
oldest undecided step is stale, one more than `future_steps` ahead is refused, and packets buffered early
survive the next measurement; a second, different packet under a key is an alarm, never fused."""
import numpy as np
import pytest

from uav_ipp_agent.belief import quantize_increments
from uav_ipp_agent.camera import CameraModel, likelihood_to_logodds
from uav_ipp_agent.lattice import Lattice
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.onboard import OnboardAgent, make_decider
from uav_ipp_agent.packets import CellPatch, TeamPacket, encode_patch
from uav_ipp_agent.rejections import CONFLICTING_PACKETS, DUPLICATE_PACKETS, FUSED_PACKETS, REJECTED_PACKETS, Rejected

NODE = np.array([4, 4, 0])                  # UAV 0 measures here every step
TEAMMATE = NODE + [1, 0, 0]                 # UAV 1's node


def small_config():
    return MissionConfig(n_agents=3, budget=4, seed=2)


def image(config, value=0.8):
    return np.full((config.camera.pixels, config.camera.pixels), value, np.float32)


def packet(config, sequence, step, sender=1, value=0.7):
    """UAV `sender`'s radio packet: one patch over its footprint at TEAMMATE."""
    lattice, camera = Lattice.from_config(config), CameraModel(config)
    position = lattice.position(TEAMMATE)
    codes, scale, _ = quantize_increments(likelihood_to_logodds(image(config, value), config.belief.logodds_clip))
    patch = encode_patch(camera.footprints(position), codes, scale)
    return TeamPacket(sender, sequence, step, position, config.budget - step, (patch,))


def new_agent(config):
    return OnboardAgent(config, 0, make_decider('lawnmower', config, 0))


def measure(agent):
    agent.measure(Lattice.from_config(agent.config).position(NODE), image(agent.config))


def finish_round(agent):
    agent.close_round(agent.step)
    return agent.decide()


def agent_after_rounds(config, rounds):
    """Agent 0 after `rounds` fused rounds, UAV 1's packet of round s with sequence s, then measuring the next step."""
    agent = new_agent(config)
    for step in range(rounds):
        measure(agent)
        assert agent.receive(packet(config, step, step))
        finish_round(agent)
    measure(agent)
    return agent


def test_a_key_is_remembered_through_the_oldest_remembered_round_and_forgotten_after_it():
    """Defect: the remembered-keys window one round too short (keep = step - 1, or `>` for `>=`) lets a key fused
    two rounds ago be taken again; one round too long (keep = step - 3) keeps keys past the window. A packet under
    a remembered key that says something else (here: another step) is a conflict, never fused."""
    config = small_config()
    agent = agent_after_rounds(config, 3)                     # rounds 0, 1, 2 fused; step 3 measured
    assert agent.step == 3 and agent.counts[FUSED_PACKETS] == 3
    for sequence in (1, 2):                                   # rounds 1 = step - 2 and 2 = step - 1: remembered
        with pytest.raises(Rejected, match='ALARM'):
            agent.receive(packet(config, sequence, 3))
    assert agent.counts[CONFLICTING_PACKETS] == 2 and agent.counts[DUPLICATE_PACKETS] == 0
    assert agent.receive(packet(config, 0, 3))                # round 0 = step - 3: forgotten, a new packet again
    assert agent.counts[REJECTED_PACKETS] == 0
    decision = finish_round(agent)
    assert decision.heard == (1,) and agent.counts[FUSED_PACKETS] == 4   # the conflicting ones are not fused

    control = agent_after_rounds(config, 3)                   # the same mission without them
    assert control.receive(packet(config, 0, 3))
    finish_round(control)
    np.testing.assert_array_equal(agent.belief.logodds, control.belief.logodds)

    with pytest.raises(Rejected, match='ALARM'):              # a key in conflict stays refused
        agent.receive(packet(config, 1, 4))
    fresh = agent_after_rounds(config, 3)
    finish_round(fresh)
    measure(fresh)                                            # step 4: round 1 = step - 3 is forgotten
    assert fresh.receive(packet(config, 1, 4))
    with pytest.raises(Rejected, match='ALARM'):              # round 2 = step - 2 is not
        fresh.receive(packet(config, 2, 4))


def test_a_second_different_packet_under_one_key_is_an_alarm_and_neither_is_fused():
    """An impostor's packet claiming a teammate's next (sender, sequence) must not make the genuine one a
    "duplicate" (first-wins): both are dropped, the conflict is counted; a true re-delivery is a duplicate."""
    config = small_config()
    agent = agent_after_rounds(config, 1)                     # step 1 measured
    genuine, forged = packet(config, 1, 1, value=0.7), packet(config, 1, 1, value=0.95)
    assert agent.receive(forged)                              # first: buffered
    with pytest.raises(Rejected, match='ALARM'):
        agent.receive(genuine)
    with pytest.raises(Rejected, match='ALARM'):
        agent.receive(forged)                                 # a resend of either stays refused
    assert agent.counts[CONFLICTING_PACKETS] == 2
    assert finish_round(agent).heard == ()                    # neither was fused
    control = agent_after_rounds(config, 1)
    finish_round(control)
    np.testing.assert_array_equal(agent.belief.logodds, control.belief.logodds)
    again = agent_after_rounds(config, 1)
    assert again.receive(genuine) and not again.receive(genuine)
    assert again.counts[DUPLICATE_PACKETS] == 1 and again.counts[CONFLICTING_PACKETS] == 0


def test_a_patch_scale_beyond_what_a_measurement_gives_is_refused():
    config = small_config()
    agent = agent_after_rounds(config, 1)
    good = packet(config, 1, 1)
    patch = good.patches[0]
    assert patch.scale <= agent.max_patch_scale
    for scale in (3e38, agent.max_patch_scale * 1.01):
        bad = TeamPacket(1, 1, 1, good.position, good.remaining,
                         (CellPatch(patch.row0, patch.col0, patch.codes, scale),))
        with pytest.raises(Rejected, match='scale'):
            agent.receive(bad)
    assert agent.receive(good)


def test_stale_and_future_edges_of_the_step_window():
    """Defect: an off-by-one in the window of steps a packet may carry (the `expected` oldest step, `<` / `>`):
    undecided at step s it takes s .. s + future_steps, decided it takes s + 1 .. s + 1 + future_steps."""
    config = small_config()
    agent = agent_after_rounds(config, 1)                     # round 0 fused; step 1 measured, undecided
    assert agent.future_steps == 1
    with pytest.raises(Rejected, match='stale'):
        agent.receive(packet(config, 10, 0))
    assert agent.receive(packet(config, 11, 1))
    assert agent.receive(packet(config, 12, 2))               # s + future_steps: the last step buffered
    with pytest.raises(Rejected, match='too far ahead'):
        agent.receive(packet(config, 13, 3))
    assert agent.counts[REJECTED_PACKETS] == 2
    finish_round(agent)                                       # decided at step 1
    logodds = agent.belief.logodds.copy()
    with pytest.raises(Rejected, match='stale'):              # a re-delivery of round 1's packet: stale, not fused
        agent.receive(packet(config, 11, 1))
    with pytest.raises(Rejected, match='stale'):
        agent.receive(packet(config, 14, 1))
    assert agent.receive(packet(config, 15, 2))
    assert agent.receive(packet(config, 16, 3))               # s + 1 + future_steps
    with pytest.raises(Rejected, match='too far ahead'):
        agent.receive(packet(config, 17, 4))
    assert agent.counts[REJECTED_PACKETS] == 5 and agent.counts[DUPLICATE_PACKETS] == 0
    np.testing.assert_array_equal(agent.belief.logodds, logodds)


def test_a_packet_buffered_early_survives_the_next_measurement_and_stays_deduplicated():
    """Defect: _forget_old_rounds dropping the pending packets of the step just measured (`<=` for `<`), which loses
    every packet that arrived a step early, or a buffered packet accepted a second time."""
    config = small_config()
    agent = new_agent(config)
    measure(agent)                                            # step 0
    assert agent.receive(packet(config, 1, 1))                # UAV 1 is a step ahead
    assert agent.receive(packet(config, 0, 0))
    assert finish_round(agent).heard == (1,) and agent.counts[FUSED_PACKETS] == 1
    assert not agent.receive(packet(config, 1, 1))            # still buffered for step 1
    measure(agent)                                            # step 1
    assert not agent.receive(packet(config, 1, 1))            # ... and after the measurement
    assert agent.counts[DUPLICATE_PACKETS] == 2
    assert finish_round(agent).heard == (1,) and agent.counts[FUSED_PACKETS] == 2
