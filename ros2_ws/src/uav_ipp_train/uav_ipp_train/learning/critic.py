"""The centralized critics (training only): COMA's Q of each of agent i's actions given the others' actions,
and MAPPO's state value of agent i (`value_critic`: the same network without the action inputs).

Input of one (mission state, agent i) sample:
  * the global critic planes ``(5, Bh, Bw)`` (`features.CRITIC_PLANES`: budget, (f) all positions,
    (g) global map state, (h) its weighted entropy, (i) all footprints),
  * agent i's own actor planes ``(7, Bh, Bw)`` (what it knew: its id, budget, egocentric view, belief),
  * agent i's id one-hot ``(N,)`` and the other agents' chosen actions one-hot ``(N * A,)`` with agent
    i's own slot zeroed.
The conv trunk reads the 12 stacked planes (with ``egocentric``, also the global map planes (g)-(i) and
agent i's map planes re-centred on agent i, as the actor sees them); the id and actions join the
flattened features before the MLP, whose output is ``Q(s, (u^-i, a))`` for every action a of agent i: one
pass gives all the counterfactuals the COMA baseline needs.

The critic always reads the pooled planes, whatever ADR encoder the actor uses: it never flies, and
keeping its input fixed makes the none / PCA / AE comparison a comparison of actors only.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import nn
from torch.nn import functional as F

from uav_ipp_agent.actor import egocentric_window, grid_position
from uav_ipp_agent.features import ACTOR_PLANES, CRITIC_PLANES, MAP_PLANES

GLOBAL_MAP_PLANES = slice(CRITIC_PLANES.index('global_probability'), len(CRITIC_PLANES))  # (g), (h), (i)


@dataclass(frozen=True)
class CriticArchitecture:
    """Conv trunk over the stacked critic + actor planes, then an MLP head to one Q per action."""

    conv_channels: tuple[int, ...] = (16, 32)
    conv_strides: tuple[int, ...] = (1, 2)
    kernel_size: int = 3
    hidden: tuple[int, ...] = (256,)
    egocentric: bool = True

    def __post_init__(self):
        if len(self.conv_channels) != len(self.conv_strides):
            raise ValueError(f'conv_channels {self.conv_channels} and conv_strides {self.conv_strides} '
                             'must have the same length')

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'CriticArchitecture':
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


class CriticNetwork(nn.Module):
    """``Q (B, A)`` from state planes ``(B, 5, Bh, Bw)``, agent planes ``(B, 13, Bh, Bw)``, and the one-hots."""

    def __init__(self, n_agents: int, n_actions: int, grid_shape=(11, 11),
                 architecture: CriticArchitecture = CriticArchitecture(), *, reads_actions: bool = True):
        super().__init__()
        self.n_agents, self.n_actions, self.grid_shape = n_agents, n_actions, tuple(grid_shape)
        self.architecture = architecture
        self.reads_actions = reads_actions   # False: a state-value critic V(s, i) (`value_critic`, MAPPO)
        layers, c_in = [], len(CRITIC_PLANES) + len(ACTOR_PLANES)
        if architecture.egocentric:
            c_in += (GLOBAL_MAP_PLANES.stop - GLOBAL_MAP_PLANES.start) + (MAP_PLANES.stop - MAP_PLANES.start)
        h, w = self.grid_shape
        k = architecture.kernel_size
        for c_out, stride in zip(architecture.conv_channels, architecture.conv_strides):
            layers += [nn.Conv2d(c_in, c_out, k, stride, k // 2), nn.ReLU()]
            c_in = c_out
            h, w = (h + 2 * (k // 2) - k) // stride + 1, (w + 2 * (k // 2) - k) // stride + 1
        self.trunk = nn.Sequential(*layers, nn.Flatten())
        head, width = [], c_in * h * w + n_agents + n_agents * n_actions * reads_actions
        for hidden in architecture.hidden:
            head += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        head.append(nn.Linear(width, n_actions))
        self.head = nn.Sequential(*head)

    def forward(self, state: torch.Tensor, agent_planes: torch.Tensor, agent_ids: torch.Tensor,
                joint_actions: torch.Tensor) -> torch.Tensor:
        """agent_ids: ``(B,)`` int64; joint_actions: ``(B, N)`` int64 chosen actions of the whole team."""
        planes = [state, agent_planes]
        if self.architecture.egocentric:
            row, col = grid_position(agent_planes[:, ACTOR_PLANES.index('position')])
            planes.append(egocentric_window(torch.cat([state[:, GLOBAL_MAP_PLANES], agent_planes[:, MAP_PLANES]], 1),
                                            row, col))
        x = self.trunk(torch.cat(planes, dim=1))
        if not self.reads_actions:
            return self.head(torch.cat([x, F.one_hot(agent_ids, self.n_agents).float()], dim=1))
        return self.head(torch.cat([x, *self.action_inputs(agent_ids, joint_actions)], dim=1))

    def action_inputs(self, agent_ids: torch.Tensor, joint_actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(agent id one-hot ``(B, N)``, the others' actions one-hot ``(B, N * A)``, own slot zeroed)."""
        ids = F.one_hot(agent_ids, self.n_agents).float()
        others = F.one_hot(joint_actions.clamp(0, self.n_actions - 1), self.n_actions).float()
        others = others * (1.0 - ids)[:, :, None]
        return ids, others.flatten(1)


def value_critic(n_agents: int, grid_shape=(11, 11), architecture: CriticArchitecture = CriticArchitecture()
                 ) -> CriticNetwork:
    """``V(s, i)`` ``(B, 1)``: the same inputs without the actions (MAPPO's agent-specific global state)."""
    return CriticNetwork(n_agents, 1, grid_shape, architecture, reads_actions=False)
