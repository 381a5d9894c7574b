"""COMA (or MAPPO) training of the decentralized actors on the batched in-process missions.

One process. A *cycle* collects ``episodes_per_cycle`` complete missions with the current actor
(``n_envs`` missions stepped at once, split evenly over ``scenarios``; one batched actor forward for
every mission x agent per step; actions sampled from the bounded policy with the annealed ``eps``),
then runs one learner update: `coma.ComaLearner` (the paper's method, ``learner='coma'``) or
`mappo.MappoLearner` (``learner='mappo'``: value critic, GAE, clipped objective). Every ``eval_every``
cycles (and before the first) the greedy actor flies fixed validation missions (`evaluation.run_missions`);
the windowed validation metric drives early stopping, and the best evaluation's actor is exported as ``policy.pt``.

Seeds: everything derives from ``TrainConfig.seed`` (torch init, action sampling, minibatch order);
training mission k uses seed ``TRAIN_SEED_BASE + 10_000_000 * seed + k``, validation missions
``VALIDATION_SEED_BASE + j``; both ranges are disjoint from `evaluation.HELD_OUT_SEED_BASE` (the
test missions).

Reward scale: the environment reward is ``alpha * u + beta`` with u the relative weighted-entropy
reduction of the global map. The paper's Eq. 1 values (0.2, 0.5) give rewards of 0.50 +- 0.01: measured
on 16 missions x 3 scenarios, u per step is ~0.020 for random and ~0.048 for greedy IG flights, so the
whole difference between a poor and a good action is ~0.006 reward, below the critic's fitting error of a
~7.0 constant return. Training therefore uses the IROS 2023 code's ``22 u - 0.5`` (per-step reward
~ -0.06 random, ~ +0.55 greedy, centred near 0); it is set through ``MissionConfig.replace(reward=...)``,
and the paper's Figure 10-15 training rewards (0.25-0.35 per step) are consistent with this scale, not
with Eq. 1's.

Default settings, and why (measured on this 2-core machine):

* 30 missions per cycle, 2 passes of 120-sample minibatches. Collecting a mission costs ~17 ms, far less
  than learning from it, and the critic's grasp of each agent's own action is what COMA's advantage
  needs: fit on the returns of 128 random-policy missions, the critic's Q over an agent's own actions
  did not correlate with the actions' real one-step rewards (r ~ 0.0, it memorised the returns); on 512
  missions it did (r ~ 0.3). Fresh missions every cycle beat more passes over few: 8 missions x 4 passes
  per cycle flew at random-policy level on held-out missions after 150 cycles; 30 x 2 went from a -2.7 to
  a +4.8 validation return in 400 cycles.
* Actor Adam 5e-5, critic 1e-3, tau 0.01: with the actor at 1e-4 or above the policy went deterministic
  within ~60 cycles on noise advantages, before the critic knew anything (Adam's steps do not shrink with
  the advantages); the critic needs ~20x the actor's rate to lead.
* Egocentric map views in actor and critic (`uav_ipp_agent.actor.egocentric_window`): the same critic fit
  gave own-action correlations 0.31-0.35 with them, 0.10-0.29 without.
* Conv trunks 16 (stride 1) -> 32 (stride 2) channels, 3 x 3: stride-1 32-channel layers cost 2-4x more per
  update on this CPU for no measured gain; the actor decides in ~0.5 ms per UAV on 1 thread.

Run folder::

    config.json        the TrainConfig, the resolved mission and the versions (code revision, libraries, CPU)
                       of the process that last started or resumed the run
    checkpoint.pt      latest full state (actor, critic, target critic, optimizers, RNGs, counters,
                       history, early-stopping state, config, encoder hash): ``--resume`` reads it
    policy.pt          actor of the best validation score (+ policy.encoder.npz for pca / ae)
    last_policy.pt     actor at the end of training
    history.csv        one row per cycle (rewards, Q, entropy, losses, eps, timings, validation scores)
    evaluations.json   every validation result
    encoder.npz        copy of the encoder artifact trained with (pca / ae); a new run in a folder without a
                       checkpoint replaces another encoder's copy, one beside a checkpoint refuses it
    tb/                TensorBoard scalars
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from uav_ipp_agent.actor import (
    ActorArchitecture,
    ActorInputSpec,
    ActorNetwork,
    ActorPolicy,
    file_sha256,
    plain_values,
    sample_actions,
    save_policy,
)
from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.encoders import ENCODER_KINDS, library_versions, load_encoder
from uav_ipp_agent.features import ACTOR_PLANES, MAP_CHANNELS, PlanningGrid
from uav_ipp_agent.mission import MissionConfig, RewardConfig, load_mission
from uav_ipp_sim.batched_world import BatchedMissions
from uav_ipp_sim.mission_workers import MissionWorkers, reset_worlds, step_worlds
from uav_ipp_sim.team_policies import ActorTeamPolicy, observe
from uav_ipp_sim.terrain import GENERATED_SCENARIOS, PAPER_SCENARIOS
from uav_ipp_train.learning.coma import ComaConfig, ComaLearner, EpisodeBatch
from uav_ipp_train.learning.critic import CriticArchitecture, CriticNetwork, value_critic
from uav_ipp_train.learning.evaluation import run_missions
from uav_ipp_train.learning.mappo import MappoConfig, MappoLearner

TRAIN_SEED_BASE = 100_000_000
VALIDATION_SEED_BASE = 20_000_000
CHECKPOINT_FORMAT = 'uav_ipp_training_checkpoint'
CHECKPOINT_FORMAT_VERSION = 1
# Validation scores (means over the validation missions) and whether lower or higher is better;
# 'quality' = F1 - ROI entropy weighs the two map metrics of the evaluation table alike.
EVAL_METRICS = {'roi_entropy': 'min', 'f1': 'max', 'return': 'max', 'quality': 'max'}
LEARNERS = ('coma', 'mappo')
# 'auto' measures the scenarios and applies select_encoder's rule (adr/encoder_auto.py).
TRAIN_ENCODER_CHOICES = ENCODER_KINDS + ('auto',)


class CheckpointError(ValueError):
    """A training checkpoint is unreadable, corrupted, or does not match the run it should resume."""


# ---- configuration -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (presets in PRESETS; `replace` for overrides)."""

    preset: str = 'default'
    seed: int = 0
    mission_path: str = ''                 # mission YAML; '' = the packaged paper setup
    scenarios: tuple[str, ...] = PAPER_SCENARIOS
    reward_alpha: float = 22.0             # see the module doc: the IROS 2023 code's reward scale
    reward_beta: float = -0.5
    encoder: str = 'none'                  # none | pca | ae | uae | auto (measured and chosen: adr/encoder_auto.py)
    encoder_path: str = ''                 # artifact for pca / ae / uae
    lookahead: bool = False                # the actor reads the lookahead planes (features.ACTOR_PLANES 7-12)
    imitation_cycles: int = 0              # first cycles clone greedy_weighted's decisions (lookahead only)
    n_envs: int = 30                       # missions stepped at once
    episodes_per_cycle: int = 30           # a multiple of n_envs
    cycles: int = 1300
    eps_start: float = 0.5
    eps_end: float = 0.02
    eps_anneal_cycles: int = 900
    learner: str = 'coma'                  # coma (the paper's) | mappo (learning/mappo.py)
    coma: ComaConfig = field(default_factory=ComaConfig)
    mappo: MappoConfig = field(default_factory=MappoConfig)
    actor: ActorArchitecture = field(default_factory=ActorArchitecture)
    critic: CriticArchitecture = field(default_factory=CriticArchitecture)
    eval_every: int = 50                   # cycles between validations (one also runs before training)
    eval_missions: int = 16                # validation missions per scenario
    eval_metric: str = 'quality'           # quality (F1 - ROI entropy) | roi_entropy | f1 | return
    eval_window: int = 3                   # validations averaged for early stopping
    patience: int = 10                     # validations without windowed improvement before stopping
    min_delta: float = 0.0
    checkpoint_every: int = 50
    threads: int = 2
    workers: int = 1                       # mission worker processes for collection (1: in process; same batches)
    encode_chunk: int = 256                # UAVs per encoder call

    def __post_init__(self):
        if self.encoder not in TRAIN_ENCODER_CHOICES:
            raise ValueError(f'encoder must be one of {TRAIN_ENCODER_CHOICES}, got {self.encoder!r}')
        if self.encoder not in ('none', 'auto') and not self.encoder_path:
            raise ValueError(f'encoder {self.encoder!r} needs encoder_path (an artifact from fit_encoder)')
        if not self.scenarios or self.n_envs < len(self.scenarios):
            raise ValueError(f'n_envs {self.n_envs} must give every scenario of {self.scenarios} a mission')
        if self.episodes_per_cycle < self.n_envs or self.episodes_per_cycle % self.n_envs:
            raise ValueError(f'episodes_per_cycle {self.episodes_per_cycle} must be a multiple of n_envs {self.n_envs}')
        if self.learner not in LEARNERS:
            raise ValueError(f'learner must be one of {LEARNERS}, got {self.learner!r}')
        if self.imitation_cycles and not self.lookahead:
            raise ValueError('imitation_cycles > 0 clones the greedy teacher from the lookahead planes: set lookahead')
        if self.eval_metric not in EVAL_METRICS:
            raise ValueError(f'eval_metric must be one of {sorted(EVAL_METRICS)}, got {self.eval_metric!r}')
        for name in ('cycles', 'eval_every', 'eval_missions', 'eval_window', 'patience', 'checkpoint_every',
                     'threads', 'workers', 'encode_chunk', 'eps_anneal_cycles'):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)}')

    def replace(self, **changes) -> 'TrainConfig':
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return plain_values(dataclasses.asdict(self), str_keys=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> 'TrainConfig':
        data = dict(data)
        data['scenarios'] = tuple(data['scenarios'])
        data['coma'] = ComaConfig(**data['coma'])
        data['mappo'] = MappoConfig(**data.get('mappo', {}))   # runs from before MAPPO have none: COMA runs
        data['actor'] = ActorArchitecture.from_dict(data['actor'])
        data['critic'] = CriticArchitecture.from_dict(data['critic'])
        return cls(**data)

    def eps(self, cycle: int) -> float:
        """Exploration of the bounded softmax, linear from eps_start to eps_end over eps_anneal_cycles."""
        fraction = min(1.0, cycle / self.eps_anneal_cycles)
        return self.eps_start + (self.eps_end - self.eps_start) * fraction


PRESETS: dict[str, TrainConfig] = {
    # CI: one scenario, 40 cycles of 24 missions, about 40 s on 2 free cores; validates every 10 cycles.
    'smoke': TrainConfig(preset='smoke', scenarios=('strip',), n_envs=24, episodes_per_cycle=24, cycles=40,
                         eps_anneal_cycles=50, coma=ComaConfig(actor_lr=2e-4, data_passes=2, batch_size=112),
                         eval_every=10, eval_missions=8, patience=50, checkpoint_every=20),
    # The shipped default policy, <= 30 min on the 2-core machine (1.1 s per cycle measured by
    # bench/bench_training.py, + 27 validations of ~4 s): the three scenarios mixed, 1300 cycles of 30 missions.
    'default': TrainConfig(preset='default'),
    # The shipped policy since the lookahead planes (docs/experiments/lookahead.md): the actor also reads the
    # expected gain of each move, weighted 20 in its logits at initialization (about greedy_weighted's flight),
    # clones greedy_weighted for 20 cycles (DAgger-style: on its own rollouts) while the critic learns, then
    # COMA fine-tunes it at a lower rate with the teacher's cross-entropy kept in the loss (plain COMA from the
    # clone lost a third of its validation quality in 20 cycles); random_field joins the paper's scenarios.
    'lookahead': TrainConfig(preset='lookahead', scenarios=GENERATED_SCENARIOS, lookahead=True,
                             actor=ActorArchitecture(lookahead_init_scale=20.0), imitation_cycles=20, cycles=100,
                             eps_start=0.05, eps_end=0.02, eps_anneal_cycles=100, eval_every=10, patience=8,
                             coma=ComaConfig(actor_lr=2e-5, imitation_lr=1e-4, imitation_coef=0.5)),
    # MAPPO beside COMA on the lookahead recipe (docs/experiments/lookahead.md): the same warm start and
    # teacher cross-entropy, then the clipped objective on GAE advantages from a value critic.
    'lookahead_mappo': TrainConfig(preset='lookahead_mappo', scenarios=GENERATED_SCENARIOS, lookahead=True,
                                   actor=ActorArchitecture(lookahead_init_scale=20.0), imitation_cycles=20,
                                   cycles=100, eps_start=0.05, eps_end=0.02, eps_anneal_cycles=100, eval_every=10,
                                   patience=8, learner='mappo', mappo=MappoConfig(imitation_coef=0.5)),
    # The paper's scale (mission-parameters.md): 1500 cycles of 5 passes x 600-sample batches, Adam with the
    # IROS code's learning rates (the paper's "momentum 0.9" read as Adam's beta1), patience 100 cycles.
    'paper': TrainConfig(preset='paper', n_envs=18, episodes_per_cycle=18, cycles=1500, eps_anneal_cycles=1500,
                         coma=ComaConfig(actor_lr=1e-5, critic_lr=1e-4, data_passes=5, batch_size=600, tau=0.01),
                         eval_every=10, eval_missions=50, eval_window=5, patience=10, checkpoint_every=10),
}


def mission_configs(config: TrainConfig, base: MissionConfig | None = None) -> dict[str, MissionConfig]:
    """The mission of every training scenario, with the training reward scale."""
    base = base if base is not None else load_mission(config.mission_path or None)
    reward = RewardConfig(alpha=config.reward_alpha, beta=config.reward_beta)
    return {name: base.replace(scenario=dataclasses.replace(base.scenario, name=name), reward=reward)
            for name in config.scenarios}


# ---- early stopping ------------------------------------------------------------------------------------

class EarlyStopping:
    """Stops after ``patience`` validations whose windowed mean did not beat the best windowed mean."""

    def __init__(self, mode: str, window: int, patience: int, min_delta: float = 0.0):
        self.mode, self.window, self.patience, self.min_delta = mode, window, patience, min_delta
        self.values: list[float] = []
        self.best_windowed: float | None = None
        self.stale = 0

    def update(self, value: float) -> bool:
        """Record one validation score; True when training should stop."""
        self.values.append(float(value))
        windowed = float(np.mean(self.values[-self.window:]))
        sign = -1.0 if self.mode == 'min' else 1.0
        if self.best_windowed is None or sign * (windowed - self.best_windowed) > self.min_delta:
            self.best_windowed, self.stale = windowed, 0
        else:
            self.stale += 1
        return self.stale >= self.patience

    def state_dict(self) -> dict:
        return {'values': list(self.values), 'best_windowed': self.best_windowed, 'stale': self.stale}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.values = list(state['values'])
        self.best_windowed, self.stale = state['best_windowed'], int(state['stale'])


# ---- the trainer ------------------------------------------------------------------------------------------

class Trainer:
    """Builds missions, networks and learner from a TrainConfig; `train()` runs cycles until done or stopped."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, *, progress: bool = False,
                 tensorboard: bool = True, mission: MissionConfig | None = None, resuming: bool = False):
        self.config, self.run_dir = config, Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.progress, self.tensorboard = progress, tensorboard
        torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0xC0A]))

        self.base_mission = mission if mission is not None else load_mission(config.mission_path or None)
        self.missions = mission_configs(config, self.base_mission)
        self.n_agents = self.base_mission.n_agents
        self.budget = self.base_mission.budget
        grid_shape = PlanningGrid(self.missions[config.scenarios[0]]).shape

        self.encoder_path, self.encoder_sha256, encoder = None, None, None
        self.encoder_choice = None
        if config.encoder == 'auto':  # measure the scenarios, apply the selection rule, fly what it picks
            from uav_ipp_train.adr.encoder_auto import choose_training_encoder
            choice = choose_training_encoder(self.base_mission, config.scenarios, self.run_dir, seed=config.seed,
                                             progress=progress)
            self.encoder_choice = choice.record
            config = self.config = config.replace(encoder=choice.kind, encoder_path=choice.encoder_path)
        elif (self.run_dir / 'encoder_choice.json').is_file():  # a resumed auto run: its config holds the choice
            self.encoder_choice = json.loads((self.run_dir / 'encoder_choice.json').read_text())
        if config.encoder != 'none':
            self.encoder_path = self.run_dir / 'encoder.npz'
            if not resuming or not self.encoder_path.exists():   # a resumed run flies its copy, whatever became
                self._copy_encoder(Path(config.encoder_path))     # of the source since
            self.encoder_sha256 = file_sha256(self.encoder_path)
            encoder = load_encoder(self.encoder_path, expected_kind=config.encoder,
                                   expected_input_shape=(len(MAP_CHANNELS), self.base_mission.grid_size,
                                                         self.base_mission.grid_size))
        actor = ActorNetwork(ActorInputSpec.for_encoder(encoder, grid_shape, config.lookahead), config.actor)
        if config.learner == 'mappo':
            self.learner = MappoLearner(actor, value_critic(self.n_agents, grid_shape, config.critic), config.mappo)
        else:
            critic = CriticNetwork(self.n_agents, actor.spec.n_actions, grid_shape, config.critic)
            self.learner = ComaLearner(actor, critic, config.coma)
        self.policy = ActorPolicy(actor, encoder)

        shares = np.array_split(np.arange(config.n_envs), len(config.scenarios))
        self.mission_workers = None
        if config.workers > 1:   # every scenario's missions split over the worker processes (mission_workers.py)
            size = self.policy.encoder_input_size if self.policy.uses_map_channels else 0   # via the shared buffer
            self.mission_workers = MissionWorkers([(self.missions[name], len(share), size)
                                                   for name, share in zip(config.scenarios, shares)], config.workers)
            self.groups = [(name, self.mission_workers.world(i)) for i, name in enumerate(config.scenarios)]
        else:
            self.groups = [(name, BatchedMissions(self.missions[name], len(share)))
                           for name, share in zip(config.scenarios, shares)]

        self.cycle = 0
        self.episodes = 0
        self.env_steps = 0
        self.history: list[dict] = []
        self.evaluations: list[dict] = []
        self.best: dict | None = None
        self.stopped = False
        self.stopper = EarlyStopping(EVAL_METRICS[config.eval_metric], config.eval_window, config.patience,
                                     config.min_delta)
        self._writer = None

    def _copy_encoder(self, source: Path) -> None:
        """The run folder's ``encoder.npz``: a copy of ``source``. A copy of another encoder (a folder reused
        for a new run) is replaced while no checkpoint was trained with it, else refused: a run never mixes
        two encoders."""
        if self.encoder_path.exists():
            if file_sha256(source) == file_sha256(self.encoder_path):
                return
            if (self.run_dir / 'checkpoint.pt').exists():
                raise CheckpointError(
                    f'{self.run_dir} holds a run trained with another encoder than {source} (its encoder.npz has '
                    f'sha256 {file_sha256(self.encoder_path)}, {source} {file_sha256(source)}): resume that run '
                    'or train in a new folder')
        with atomic_write(self.encoder_path) as f:
            f.write(source.read_bytes())

    # -- rollouts --------------------------------------------------------------------------------------
    def collect(self, eps: float) -> tuple[EpisodeBatch, dict]:
        """``episodes_per_cycle`` complete missions with the sampling actor; returns the batch and stats.

        ``n_envs`` missions at a time, written into one batch allocated up front (no joined copy of the rounds)."""
        cfg, n = self.config, self.n_agents
        shape = (cfg.episodes_per_cycle, self.budget)
        grid = self.groups[0][1].grid.shape
        batch = EpisodeBatch(
            states=np.zeros((*shape, 5, *grid), np.float32),
            planes=np.zeros((*shape, n, len(ACTOR_PLANES), *grid), np.float32),
            map_features=(np.zeros((*shape, n, *self.policy.spec.encoder_output_shape), np.float32)
                          if self.policy.uses_map_channels else None),
            masks=np.zeros((*shape, n, self.policy.spec.n_actions), bool),
            actions=np.zeros((*shape, n), np.int64), rewards=np.zeros(shape, np.float32),
            dones=np.zeros(shape, bool))
        batch.dones[:, -1] = True
        stats = [self._collect_round(eps, batch, rows) for rows in
                 np.split(np.arange(cfg.episodes_per_cycle), cfg.episodes_per_cycle // cfg.n_envs)]
        return batch, {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}

    def _collect_round(self, eps: float, batch: EpisodeBatch, rows: np.ndarray) -> dict:
        """Fly one round of ``n_envs`` missions into ``batch`` rows ``rows`` (contiguous); returns its stats."""
        cfg, t_steps, n = self.config, self.budget, self.n_agents
        e = cfg.n_envs
        rows = slice(int(rows[0]), int(rows[-1]) + 1)
        states, planes, features = batch.states[rows], batch.planes[rows], batch.map_features
        features = None if features is None else features[rows]
        masks, actions, rewards = batch.masks[rows], batch.actions[rows], batch.rewards[rows]
        worlds, seeds = [m for _, m in self.groups], []
        for missions in worlds:
            seeds.append(TRAIN_SEED_BASE + 10_000_000 * cfg.seed + self.episodes + np.arange(missions.n_envs))
            self.episodes += missions.n_envs
        reset_worlds(worlds, seeds)
        splits = np.cumsum([m.n_envs for m in worlds])[:-1]   # each world's rows of the round
        interest_totals = np.concatenate([m.interest_totals() for _, m in self.groups])
        reduction = np.zeros((e, t_steps), np.float32)
        for t in range(t_steps):
            seen = [observe(m, self.policy, cfg.encode_chunk) for _, m in self.groups]
            planes[:, t] = np.concatenate([s[0] for s in seen])
            masks[:, t] = np.concatenate([s[1] for s in seen])
            if features is not None:
                features[:, t] = np.concatenate([s[2] for s in seen])
            states[:, t] = np.concatenate([m.critic_state() for _, m in self.groups])
            flat_features = None if features is None else features[:, t].reshape(e * n, *features.shape[3:])
            probs = self.policy.probabilities(planes[:, t].reshape(e * n, *planes.shape[3:]),
                                              masks[:, t].reshape(e * n, -1), flat_features, eps)
            actions[:, t] = sample_actions(probs, self.rng).reshape(e, n)
            results = step_worlds(worlds, np.split(actions[:, t], splits))
            rewards[:, t] = np.concatenate([result.rewards for result in results])
            reduction[:, t] = np.concatenate([result.entropy_reduction for result in results])
        self.env_steps += e * t_steps
        roi_entropy = (np.concatenate([m.interest_entropy() for _, m in self.groups])
                       / np.maximum(interest_totals, 1e-12))
        return {'team_reward': float(rewards.mean()), 'episode_return': float(rewards.sum(axis=1).mean()),
                'entropy_reduction': float(reduction.mean()), 'map_entropy': float(roi_entropy.mean())}

    # -- validation --------------------------------------------------------------------------------------
    def evaluate(self) -> dict:
        """Greedy actor on the fixed validation missions of every scenario: mean final metrics and return."""
        seeds = [VALIDATION_SEED_BASE + j for j in range(self.config.eval_missions)]
        team_policy = ActorTeamPolicy(self.policy, encode_chunk=self.config.encode_chunk)
        result: dict[str, float] = {}
        worlds = dict(self.groups)
        for name in self.config.scenarios:
            # the collection world of the scenario (in process or on the workers) when it is no larger than the
            # validation set (its missions are reset before every collection round anyway): no second set of maps
            world = worlds[name] if worlds[name].n_envs <= len(seeds) else None
            curves = run_missions(self.missions[name], team_policy, seeds, n_envs=min(len(seeds), 10), keep_maps=0,
                                  missions=world)
            result[f'{name}/roi_entropy'] = float(curves.final('roi_entropy').mean())
            result[f'{name}/f1'] = float(curves.final('f1').mean())
            result[f'{name}/return'] = float(curves.rewards.sum(axis=1).mean())
        for metric in ('roi_entropy', 'f1', 'return'):
            result[metric] = float(np.mean([result[f'{name}/{metric}'] for name in self.config.scenarios]))
        result['quality'] = result['f1'] - result['roi_entropy']
        return result

    def _validate(self) -> None:
        scores = self.evaluate()
        scores['cycle'] = self.cycle
        self.evaluations.append(scores)
        value = scores[self.config.eval_metric]
        # the validation before the first cycle scores the untrained network: never the one to export
        lower_is_better = EVAL_METRICS[self.config.eval_metric] == 'min'
        better = self.cycle > 0 and (self.best is None or (value < self.best['value'] if lower_is_better
                                                           else value > self.best['value']))
        if better:
            self.best = {'cycle': self.cycle, 'value': value, 'scores': dict(scores)}
            self.export_policy(self.run_dir / 'policy.pt', scores)
        self.stopped = self.stopper.update(value)
        self._scalars({f'eval/{k}': v for k, v in scores.items() if k != 'cycle'}, self.cycle)

    # -- the loop ------------------------------------------------------------------------------------------
    def train_cycle(self) -> dict:
        """One collect + update; returns this cycle's history row."""
        eps = self.config.eps(self.cycle)
        started = time.perf_counter()
        batch, rollout = self.collect(eps)
        collected = time.perf_counter()
        update = self.learner.update(batch, eps, self.rng, imitate=self.cycle < self.config.imitation_cycles)
        finished = time.perf_counter()
        self.cycle += 1
        row = {'cycle': self.cycle, 'episodes': self.episodes, 'env_steps': self.env_steps, 'eps': eps,
               **rollout, **update, 'collect_s': collected - started, 'update_s': finished - collected}
        self.history.append(row)
        self._scalars({f'train/{k}': v for k, v in row.items() if k not in ('cycle', 'episodes', 'env_steps')},
                      self.cycle)
        return row

    def train(self) -> dict:
        """Run until ``cycles`` or early stopping; writes policies, checkpoint and history; returns a summary."""
        cfg = self.config
        # versions: of the process that last started or resumed the run (code revision, libraries, CPU)
        self._write_json(self.run_dir / 'config.json', {'train': cfg.to_dict(), 'mission': self.base_mission.to_dict(),
                                                        'versions': library_versions()})
        from tqdm import tqdm
        bar = tqdm(total=cfg.cycles, initial=self.cycle, desc=f'train {cfg.preset}/{cfg.encoder}', unit='cycle',
                   disable=not self.progress)
        try:
            if not self.evaluations:
                self._validate()
            while self.cycle < cfg.cycles and not self.stopped:
                row = self.train_cycle()
                if self.cycle % cfg.eval_every == 0 or self.cycle == cfg.cycles:
                    self._validate()
                    row.update({f'eval_{k}': v for k, v in self.evaluations[-1].items() if '/' not in k})
                if self.cycle % cfg.checkpoint_every == 0 or self.cycle == cfg.cycles or self.stopped:
                    self.save_checkpoint()
                bar.update(1)
                bar.set_postfix(reward=f"{row['team_reward']:.3f}", q=f"{row['mean_q']:.2f}",
                                eval=f'{self.evaluations[-1][cfg.eval_metric]:.3f}')
        finally:
            bar.close()
            if self._writer is not None:
                self._writer.flush()
        self.export_policy(self.run_dir / 'last_policy.pt', self.evaluations[-1] if self.evaluations else {})
        self.save_checkpoint()
        self._write_history()
        return {'cycles': self.cycle, 'stopped_early': self.stopped, 'best': self.best,
                'first_evaluation': self.evaluations[0], 'last_evaluation': self.evaluations[-1],
                'policy': str(self.run_dir / 'policy.pt')}

    def close(self) -> None:
        """Stop the mission worker processes, if any (they also stop when the trainer is collected or the
        process exits)."""
        if self.mission_workers is not None:
            self.mission_workers.close()

    # -- artifacts ---------------------------------------------------------------------------------------------
    def export_policy(self, path: Path, scores: Mapping[str, Any]) -> Path:
        """The current actor as a flying policy artifact (with its encoder next to it)."""
        info = {'train_config': self.config.to_dict(), 'mission': self.base_mission.to_dict(), 'cycle': self.cycle,
                'validation': dict(scores), 'encoder_sha256': self.encoder_sha256}
        if self.encoder_choice is not None:
            info['encoder_choice'] = self.encoder_choice   # train --encoder auto: what was measured and chosen
        return save_policy(path, self.learner.actor, self.encoder_path, info)

    def checkpoint_state(self) -> dict:
        return {'format': CHECKPOINT_FORMAT, 'format_version': CHECKPOINT_FORMAT_VERSION,
                'config': self.config.to_dict(), 'mission': self.base_mission.to_dict(),
                'encoder': {'kind': self.config.encoder, 'sha256': self.encoder_sha256},
                'progress': {'cycle': self.cycle, 'episodes': self.episodes, 'env_steps': self.env_steps},
                'learner': self.learner.state_dict(),
                'rng': {'numpy': self.rng.bit_generator.state, 'torch': torch.get_rng_state()},
                'early_stopping': self.stopper.state_dict(), 'stopped': self.stopped, 'best': self.best,
                'history': self.history, 'evaluations': self.evaluations, 'library_versions': library_versions(),
                'saved_utc': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}

    def save_checkpoint(self, path: Path | None = None) -> Path:
        """Write the full training state atomically (temp file + fsync + rename)."""
        path = Path(path) if path is not None else self.run_dir / 'checkpoint.pt'
        buffer = io.BytesIO()
        torch.save(plain_values(self.checkpoint_state(), str_keys=False), buffer)
        with atomic_write(path) as f:
            f.write(buffer.getvalue())
        self._write_history()
        return path

    @classmethod
    def resume(cls, checkpoint: str | Path, *, cycles: int | None = None, progress: bool = False,
               tensorboard: bool = True) -> 'Trainer':
        """Continue a run from its checkpoint (a run folder or a checkpoint.pt); ``cycles`` may extend it."""
        checkpoint = Path(checkpoint)
        if checkpoint.is_dir():
            checkpoint = checkpoint / 'checkpoint.pt'
        state = read_checkpoint(checkpoint)
        config = TrainConfig.from_dict(state['config'])
        if cycles is not None:
            config = config.replace(cycles=cycles)
        trainer = cls(config, checkpoint.parent, progress=progress, tensorboard=tensorboard,
                      mission=load_mission(state['mission']), resuming=True)
        if trainer.encoder_sha256 != state['encoder']['sha256']:
            raise CheckpointError(f'checkpoint {checkpoint} was trained with encoder sha256 '
                                  f'{state["encoder"]["sha256"]}, '
                                  f'the run folder holds {trainer.encoder_sha256}')
        try:
            trainer.learner.load_state_dict(state['learner'])
        except (KeyError, RuntimeError, ValueError) as error:
            raise CheckpointError(f'checkpoint {checkpoint} does not match the configured networks: {error}') from error
        progress_state = state['progress']
        trainer.cycle, trainer.episodes = int(progress_state['cycle']), int(progress_state['episodes'])
        trainer.env_steps = int(progress_state['env_steps'])
        trainer.rng.bit_generator.state = state['rng']['numpy']
        torch.set_rng_state(state['rng']['torch'])
        trainer.stopper.load_state_dict(state['early_stopping'])
        trainer.best = state['best']
        trainer.history, trainer.evaluations = list(state['history']), list(state['evaluations'])
        # A run extended past an early stop gets a fresh patience; otherwise the stop stands.
        trainer.stopped = bool(state['stopped']) and cycles is None
        if state['stopped'] and cycles is not None:
            trainer.stopper.stale = 0
        return trainer

    # -- logging -------------------------------------------------------------------------------------------
    def _scalars(self, values: Mapping[str, float], step: int) -> None:
        if not self.tensorboard:
            return
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter
            self._writer = SummaryWriter(str(self.run_dir / 'tb'), purge_step=step)
        for name, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self._writer.add_scalar(name, value, step)

    def _write_history(self) -> None:
        if self.history:
            columns = list(dict.fromkeys(k for row in self.history for k in row))
            text = io.StringIO()
            writer = csv.DictWriter(text, fieldnames=columns)
            writer.writeheader()
            writer.writerows(self.history)
            with atomic_write(self.run_dir / 'history.csv', 'w') as f:
                f.write(text.getvalue())
        self._write_json(self.run_dir / 'evaluations.json', self.evaluations)

    @staticmethod
    def _write_json(path: Path, data) -> None:
        with atomic_write(path, 'w') as f:
            json.dump(plain_values(data, str_keys=False), f, indent=2)


def without_timings(rows):
    """`rows` (history rows, or table rows) without their wall-time columns (`*_s`, `*_s_ci95`): what is
    left is what two runs of the same seed must share bit for bit, wherever and however fast they ran."""
    return [{k: v for k, v in row.items() if not k.endswith(('_s', '_s_ci95'))} for row in rows]


def read_checkpoint(path: str | Path) -> dict:
    """Load a training checkpoint with ``weights_only`` torch loading; raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f'checkpoint {path} does not exist')
    try:
        state = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as error:
        raise CheckpointError(f'checkpoint {path} is corrupted or not a checkpoint ({type(error).__name__})') from error
    if not isinstance(state, dict) or state.get('format') != CHECKPOINT_FORMAT:
        raise CheckpointError(f'{path} is not a uav_ipp training checkpoint')
    if state.get('format_version') != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(f'checkpoint {path} has format version {state.get("format_version")}, '
                              f'this code reads {CHECKPOINT_FORMAT_VERSION}')
    return state
