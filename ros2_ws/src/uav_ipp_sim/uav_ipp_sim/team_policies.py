"""Team policies for the batched world: every UAV of every mission decides as its agent node would.

A *team policy* is any callable ``team_policy(missions: BatchedMissions) -> actions (E, N)``; it may
also have ``reset(missions, envs)``, called after missions start. `OnboardTeamPolicy` makes every
UAV decide exactly as its agent node does (`uav_ipp_agent.onboard.make_decider`): one decider per UAV
seeded from the mission seed, all UAVs deciding at once from what each knows (its own belief, the
teammates heard this step). So a batched rollout and a mission of the ROS graph with the same seed
fly the same paths (tests/test_graph_parity.py). Training, evaluation and ADR map collection all
fly their missions through these.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from uav_ipp_agent.actor import ActorPolicy, sample_actions
from uav_ipp_agent.features import MAP_CHANNELS
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_agent.onboard import make_decider
from uav_ipp_agent.planners import AgentView

from .batched_world import BatchedMissions

BASELINE_PLANNERS = ('random', 'lawnmower', 'greedy', 'greedy_weighted')
POLICIES = BASELINE_PLANNERS + ('coma',)

TeamPolicy = Callable[[BatchedMissions], np.ndarray]


def encoded_map_features(missions: BatchedMissions, policy: ActorPolicy, chunk: int = 64) -> np.ndarray:
    """``(E, N, *encoder output)`` features of every UAV's map channels, as the agent node computes them.

    The channels come area-resampled to the encoder's input size from the grid the belief kernels keep up
    to date (`BatchedMissions.encoder_inputs`): no full-map pass; ``chunk`` UAVs per encoder call."""
    e, n = missions.n_envs, missions.n_agents
    inputs = missions.encoder_inputs(policy.encoder_input_size).reshape(e * n, len(MAP_CHANNELS), *([
        policy.encoder_input_size] * 2))
    out = np.zeros((e * n, *policy.spec.encoder_output_shape), dtype=np.float32)
    for start in range(0, e * n, chunk):
        out[start:start + chunk] = policy.encode_inputs(inputs[start:start + chunk])
    return out.reshape(e, n, *out.shape[1:])


def observe(missions: BatchedMissions, policy: ActorPolicy, chunk: int = 16, all_planes: bool = True):
    """What the actors see now: planes (E, N, 13, Bh, Bw), masks (E, N, A), encoder features or None.

    Training rollouts and evaluation both read the actors' inputs through this one function. all_planes=False
    (deciding only) leaves the lookahead planes zero when the policy does not read them; training keeps them,
    since the centralized critic reads every actor plane."""
    features = encoded_map_features(missions, policy, chunk) if policy.uses_map_channels else None
    planes = missions.actor_observations(lookahead=all_planes or policy.spec.lookahead)
    return planes, missions.action_masks(), features


class ActorTeamPolicy:
    """A trained actor as a team policy: ``team_policy(missions) -> actions (E, N)``.

    Every UAV of every mission decides from its own observation in one batched forward: the most
    probable allowed action (as the agent node flies it), or a sample when an ``rng`` is given.
    `last_probabilities` (E, N, A) holds the policy of the last call."""

    def __init__(self, policy: ActorPolicy, rng: np.random.Generator | None = None, eps: float = 0.0,
                 encode_chunk: int = 16):
        self.policy, self.rng, self.eps, self.encode_chunk = policy, rng, eps, encode_chunk
        self.last_probabilities: np.ndarray | None = None

    @classmethod
    def load(cls, policy_path, encoder_path=None, **kwargs) -> 'ActorTeamPolicy':
        return cls(ActorPolicy.load(policy_path, encoder_path), **kwargs)

    def __call__(self, missions: BatchedMissions) -> np.ndarray:
        planes, masks, features = observe(missions, self.policy, self.encode_chunk, all_planes=False)
        e, n = masks.shape[:2]
        flat_features = None if features is None else features.reshape(e * n, *features.shape[2:])
        probabilities = self.policy.probabilities(planes.reshape(e * n, *planes.shape[2:]), masks.reshape(e * n, -1),
                                                  flat_features, self.eps)
        self.last_probabilities = probabilities.reshape(e, n, -1)
        if self.rng is None:
            return np.argmax(probabilities, axis=-1).astype(np.int64).reshape(e, n)
        return sample_actions(probabilities, self.rng).reshape(e, n)


class OnboardTeamPolicy:
    """Every UAV of every mission decides with the agent node's decider (a baseline or the actor).

    Baselines get one decider per UAV, seeded as the agent nodes seed theirs. The learned actor is
    stateless, so 'coma' loads it as the agent node does (`make_decider`) and decides for the whole
    batch with `ActorTeamPolicy`; `last_probabilities` (E, N, 6) holds its action probabilities (NaN
    for baselines)."""

    def __init__(self, name: str, config: MissionConfig, policy_path: str = '', encoder_path: str = ''):
        self.name = name
        self.config = config
        self.actor: ActorTeamPolicy | None = None
        if name == 'coma':
            self.actor = ActorTeamPolicy(make_decider('coma', config, 0, policy_path, encoder_path).policy)
        elif name not in BASELINE_PLANNERS:
            raise ValueError(f'unknown team policy {name!r}; known: {", ".join(POLICIES)}')
        self.deciders: dict[int, list] = {}
        self.last_probabilities: np.ndarray | None = None

    def reset(self, missions: BatchedMissions, envs) -> None:
        """Deciders for newly started missions, seeded by the mission seed as the agent nodes are."""
        if self.actor is not None:
            return
        for env in np.atleast_1d(envs):
            config = self.config.replace(seed=int(missions.seeds[env]))
            self.deciders[int(env)] = [make_decider(self.name, config, i) for i in range(missions.n_agents)]

    def __call__(self, missions: BatchedMissions) -> np.ndarray:
        if self.actor is not None:
            actions = self.actor(missions)
            self.last_probabilities = self.actor.last_probabilities
            return actions
        masks = missions.action_masks()
        actions = np.zeros((missions.n_envs, missions.n_agents), dtype=np.int64)
        for env in range(missions.n_envs):
            nodes, links = missions.nodes[env], missions.links[env]
            for i, decider in enumerate(self.deciders[env]):
                heard = np.flatnonzero(links[i])
                view = AgentView(agent_id=i, node=tuple(int(v) for v in nodes[i]),
                                 logodds=missions.agent_logodds(env, i), action_mask=masks[env, i],
                                 remaining_budget=int(missions.remaining[env, i]),
                                 teammate_nodes={int(j): tuple(int(v) for v in nodes[j]) for j in heard},
                                 step=int(missions.steps[env]))
                actions[env, i] = decider.act(view)
        self.last_probabilities = np.full((*actions.shape, masks.shape[-1]), np.nan)
        return actions


def make_team_policy(name: str, config: MissionConfig, policy_path: str = '', encoder_path: str = '') -> TeamPolicy:
    """A team policy by name: one of BASELINE_PLANNERS, or 'coma' with a policy artifact."""
    return OnboardTeamPolicy(name, config, policy_path, encoder_path)
