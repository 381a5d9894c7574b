"""PettingZoo `ParallelEnv` of one multi-UAV mapping mission (a `BatchedMissions` of one).

Agents are ``uav_0 .. uav_{N-1}``. Each observation is a dict with ``observation``: the actor planes
(13, 11, 11) float32 (`uav_ipp_agent.features.ACTOR_PLANES`) and ``action_mask``: (6,) int8, 1 where
the action is allowed. `state()` is the critic's global state (5, 11, 11) float32. All agents act every
step and share the team reward; the episode terminates when the budget is spent.
"""
from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from uav_ipp_agent.features import ACTOR_PLANES, CRITIC_PLANES
from uav_ipp_agent.lattice import N_ACTIONS
from uav_ipp_agent.mission import MissionConfig, load_mission
from uav_ipp_sim.batched_world import BatchedMissions


class MultiUAVMappingEnv(ParallelEnv):
    """A team of UAVs mapping a terrain within an action budget (paper setup by default)."""

    metadata = {'name': 'uav_ipp_mapping_v0', 'render_modes': []}

    def __init__(self, config: MissionConfig | None = None):
        self.config = config if config is not None else load_mission()
        self.missions = BatchedMissions(self.config, n_envs=1)
        self.possible_agents = [f'uav_{i}' for i in range(self.config.n_agents)]
        self.agents: list[str] = []
        bh, bw = self.missions.grid.shape
        self._observation_space = spaces.Dict({
            'observation': spaces.Box(-1.0, 1.0, (len(ACTOR_PLANES), bh, bw), np.float32),
            'action_mask': spaces.Box(0, 1, (N_ACTIONS,), np.int8),
        })
        self.state_space = spaces.Box(-1.0, 1.0, (len(CRITIC_PLANES), bh, bw), np.float32)
        self._next_seed = self.config.seed

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return self._observation_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return spaces.Discrete(N_ACTIONS)

    def reset(self, seed=None, options=None):
        """Start a mission; `seed` fixes terrain, start poses, sensor noise and link failures."""
        if seed is None:
            seed = self._next_seed
        self._next_seed = int(seed) + 1
        self.missions.reset([int(seed)])
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {'seed': int(seed)} for a in self.agents}

    def step(self, actions):
        chosen = np.array([int(actions[a]) for a in self.possible_agents], dtype=np.int64)
        result = self.missions.step(chosen[None])
        reward = float(result.rewards[0])
        done = bool(result.terminated[0])
        observations = self._observations()
        rewards = {a: reward for a in self.agents}
        terminations = {a: done for a in self.agents}
        truncations = {a: False for a in self.agents}
        infos = {a: {'executed_action': int(result.executed_actions[0, i]),
                     'entropy_reduction': float(result.entropy_reduction[0])}
                 for i, a in enumerate(self.agents)}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self.missions.critic_state()[0]

    def metrics(self) -> dict:
        """Evaluation metrics of the fused global map (uses the ground truth)."""
        return self.missions.metrics(0)

    def _observations(self) -> dict:
        planes = self.missions.actor_observations()[0]
        masks = self.missions.action_masks()[0].astype(np.int8)
        return {a: {'observation': planes[i], 'action_mask': masks[i]}
                for i, a in enumerate(self.possible_agents)}
