"""Episode datasets on disk for the offline COMA learner: assembling, writing, reading (no rclpy).

Source: `uav_ipp_msgs/Transition` messages (topic /train/transitions), one per team step, live from the
graph (`collector` node) or from a bag (`episodes_from_bag`), or Transition-shaped records rebuilt from
a bag's mission topics (`bag_transitions`); all go through `EpisodeAssembler`, which validates every
transition (a bad one is rejected with a reason and counted, never fatal) and groups them by
`episode_id` in step order.

Layout of a dataset folder::

    DATASET/dataset.json                  format name and version, field list (written once)
    DATASET/<run>-<episode_id:06d>.npz    one episode, written atomically (temp file, fsync, rename)

A crash loses at most the episodes still open. Arrays of an episode file (T steps, N agents,
A actions); transition t is (observation before step t, action, reward of step t):

    actions          (T, N)     uint8    action taken by each agent
    action_masks     (T, N, A)  bool     allowed actions before the step
    policy_probs     (T, N, A)  float32  behaviour-policy probabilities (NaN where not published)
    actor_inputs     (T, N, *S) float32  each agent's actor input before the step (S: actor_input_shape)
    state            (T, *C)    float32  critic global state before the step (C: state_shape)
    rewards          (T,)       float32  team reward of step t (measurements taken after its actions)
    remaining_budget (T, N)     uint16   after the step
    terminated, truncated (T,)  bool     the episode ended with step t (budget spent / cut short)
    steps            (T,)       uint32   mission step index; stamps (T,) int64 ns (header stamps)
    meta             ()         str      JSON: format_version, episode_id, run, complete, reason, seed,
                                         scenario, n_agents, n_actions, has_policy_probs, source, created

`complete` is True when the episode ends with a terminated/truncated transition and has no missing
step; otherwise (collector stopped, episode superseded, gap) the file says why in `reason`, and
`EpisodeDataset` skips it unless asked (`include_incomplete=True`). The observation after the last
step is not stored: a terminal step needs none, and COMA treats a truncated end as an end as well.
`episode_batch_arrays` stacks equal-length episodes into the fields of `coma.EpisodeBatch`.
"""
from __future__ import annotations

import datetime
import json
import logging
import math
import os
import pathlib
import zipfile
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np

from uav_ipp_agent.atomic_files import atomic_write

FORMAT_NAME = 'uav_ipp_episodes'
FORMAT_VERSION = 1
TRANSITIONS_TOPIC = '/train/transitions'
# Encoder features of every step (T, N, *F), for policies with an ADR encoder; absent otherwise.
OPTIONAL_ARRAY = 'map_features'
ARRAY_FIELDS = ('actions', 'action_masks', 'policy_probs', 'actor_inputs', 'state', 'rewards',
                'remaining_budget', 'terminated', 'truncated', 'steps', 'stamps')
_PROB_SUM_TOLERANCE = 1e-3
logger = logging.getLogger(__name__)


class EpisodeFormatError(ValueError):
    """An episode file that cannot be used (unreadable, missing arrays, inconsistent shapes)."""


class TransitionRejected(ValueError):
    """A transition that breaks the Transition message's contract: `rule` (short, for counting) and detail."""

    def __init__(self, rule: str, detail: str = ''):
        super().__init__(f'{rule}: {detail}' if detail else rule)
        self.rule = rule


@dataclass
class Episode:
    """One episode's arrays (see module doc) and its metadata."""

    arrays: dict
    meta: dict

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    @property
    def length(self) -> int:
        return int(self.arrays['actions'].shape[0])

    @property
    def n_agents(self) -> int:
        return int(self.arrays['actions'].shape[1])

    @property
    def complete(self) -> bool:
        return bool(self.meta.get('complete'))

    @property
    def dones(self) -> np.ndarray:
        """(T,) bool: the episode ended with step t (terminated or truncated)."""
        return self.arrays['terminated'] | self.arrays['truncated']


# ---- assembling transitions ----------------------------------------------------------------------

def _array(msg, name: str, dtype) -> np.ndarray:
    value = getattr(msg, name)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return np.frombuffer(value, dtype=np.uint8).astype(dtype)
    return np.asarray(value, dtype=dtype).ravel()


def parse_transition(msg) -> dict:
    """Validated numpy form of one Transition (an rclpy message or a rosbags-decoded one).

    Raises TransitionRejected naming the broken rule."""
    n, a = int(msg.n_agents), int(msg.n_actions)
    if n < 1 or a < 1:
        raise TransitionRejected('empty team or action set', f'n_agents {n}, n_actions {a}')
    actions = _array(msg, 'actions', np.int64)
    masks = _array(msg, 'action_masks', np.int64)
    probs = _array(msg, 'policy_probs', np.float32)
    actor_shape = tuple(int(v) for v in _array(msg, 'actor_input_shape', np.int64))
    state_shape = tuple(int(v) for v in _array(msg, 'state_shape', np.int64))
    actor_inputs = _array(msg, 'actor_inputs', np.float32)
    state = _array(msg, 'state', np.float32)
    budget = _array(msg, 'remaining_budget', np.int64)
    if actions.size != n:
        raise TransitionRejected('wrong number of actions', f'{actions.size} for {n} agents')
    if masks.size != n * a:
        raise TransitionRejected('wrong action mask size', f'{masks.size}, expected {n} x {a}')
    if np.any((masks != 0) & (masks != 1)):
        raise TransitionRejected('action mask not 0/1')
    masks = masks.reshape(n, a).astype(bool)
    if np.any(actions >= a):
        raise TransitionRejected('action out of range', f'{int(actions.max())} not in 0..{a - 1}')
    if not np.all(masks[np.arange(n), actions]):
        raise TransitionRejected('masked action taken', f'actions {actions.tolist()}')
    if probs.size == 0:
        probs = np.full((n, a), np.nan, dtype=np.float32)
    elif probs.size != n * a:
        raise TransitionRejected('wrong policy_probs size', f'{probs.size}, expected {n} x {a}')
    else:
        probs = probs.reshape(n, a)
        if not np.all(np.isfinite(probs)) or np.any(probs < 0) or \
                np.any(np.abs(probs.sum(axis=1) - 1.0) > _PROB_SUM_TOLERANCE):
            raise TransitionRejected('policy_probs not a distribution', 'must be finite, >= 0, sum to 1 per agent')
    if not actor_shape or min(actor_shape) < 1 or actor_inputs.size != n * math.prod(actor_shape):
        raise TransitionRejected('actor_inputs size / shape mismatch',
                                 f'{actor_inputs.size} values, {n} agents x {actor_shape}')
    if not state_shape or min(state_shape) < 1 or state.size != math.prod(state_shape):
        raise TransitionRejected('state size / shape mismatch', f'{state.size} values, shape {state_shape}')
    if not (np.all(np.isfinite(actor_inputs)) and np.all(np.isfinite(state))):
        raise TransitionRejected('non-finite actor_inputs / state')
    reward = float(msg.reward)
    if not math.isfinite(reward):
        raise TransitionRejected('non-finite reward', str(reward))
    if budget.size != n:
        raise TransitionRejected('wrong remaining_budget size', f'{budget.size} for {n} agents')
    stamp = getattr(msg.header, 'stamp', None)
    stamp_ns = 0 if stamp is None else int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return {'episode_id': int(msg.episode_id), 'step': int(msg.step), 'n_agents': n, 'n_actions': a,
            'actions': actions.astype(np.uint8), 'action_masks': masks, 'policy_probs': probs,
            'has_policy_probs': not np.isnan(probs).all(),
            'actor_inputs': actor_inputs.reshape(n, *actor_shape), 'state': state.reshape(state_shape),
            'rewards': np.float32(reward), 'remaining_budget': budget.astype(np.uint16),
            'terminated': bool(msg.terminated), 'truncated': bool(msg.truncated),
            'steps': np.uint32(msg.step), 'stamps': np.int64(stamp_ns)}


@dataclass
class _OpenEpisode:
    episode_id: int
    transitions: list = field(default_factory=list)
    gap: str = ''


class EpisodeAssembler:
    """Groups validated transitions into episodes; returns each episode as soon as it is finished.

    An episode finishes with its terminated/truncated transition (complete), or when transitions of a
    newer episode arrive while it is open (superseded: one mission at a time), or on `close()`.
    Rejections are counted by reason in `rejected`; duplicates of a step already held are dropped."""

    def __init__(self, run: str = '', source: str = 'transitions', mission_info: dict | None = None,
                 keep_incomplete: bool = True):
        self.run = run or datetime.datetime.now().strftime('%Y%m%dT%H%M%S') + f'-{os.getpid()}'
        self.source = source
        self.mission_info = mission_info if mission_info is not None else {}
        self.keep_incomplete = keep_incomplete
        self.rejected: dict[str, int] = {}
        self.duplicates = 0
        self.accepted = 0
        self.last_error = ''
        self._open: _OpenEpisode | None = None
        self._finished_ids: set[int] = set()

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def add(self, msg) -> list[Episode]:
        """Feed one Transition; returns the episodes it finished (0, 1 or 2). Never raises on bad input:
        a rejected transition is counted in `rejected` by reason, `last_error` says why."""
        self.last_error = ''
        try:
            t = parse_transition(msg)
        except TransitionRejected as exc:
            self.last_error = str(exc)
            self._reject(exc.rule)
            return []
        features = getattr(msg, 'map_features', None)  # ADR encoder features (N, *F): rebuilt records only
        if features is not None:
            t['map_features'] = np.asarray(features, dtype=np.float32)
        done: list[Episode] = []
        episode_id = t['episode_id']
        if episode_id in self._finished_ids:
            self.last_error = f'episode {episode_id} already finished'
            self._reject('transition of a finished episode')
            return []
        if self._open is not None and self._open.episode_id != episode_id:
            done += self._finish('superseded by episode %d' % episode_id)
        if self._open is None:
            self._open = _OpenEpisode(episode_id)
        current = self._open
        if current.transitions:
            first, last = current.transitions[0], current.transitions[-1]
            for key in ('n_agents', 'n_actions'):
                if t[key] != first[key]:
                    self.last_error = f'{key} changed from {first[key]} to {t[key]} within episode {episode_id}'
                    self._reject(f'{key} changed within an episode')
                    return done
            for key in ('actor_inputs', 'state'):
                if t[key].shape != first[key].shape:
                    self.last_error = f'{key} shape changed within episode {episode_id}'
                    self._reject(f'{key} shape changed within an episode')
                    return done
            if t['step'] <= last['step']:
                self.duplicates += 1
                return done
            if t['step'] != last['step'] + 1 and not current.gap:
                current.gap = f"steps {last['step']} -> {t['step']} (missing transitions)"
        self.accepted += 1
        current.transitions.append(t)
        if t['terminated'] or t['truncated']:
            done += self._finish('')
        return done

    def _finish(self, reason: str) -> list[Episode]:
        current, self._open = self._open, None
        if current is None or not current.transitions:
            return []
        self._finished_ids.add(current.episode_id)
        reason = reason or current.gap
        if reason and not self.keep_incomplete:
            return []
        return [self._episode(current, complete=not reason, reason=reason)]

    def close(self, reason: str = 'collector stopped') -> list[Episode]:
        """Finish the open episode (incomplete, with `reason`)."""
        return self._finish(reason)

    def _episode(self, current: _OpenEpisode, complete: bool, reason: str) -> Episode:
        ts = current.transitions
        arrays = {name: np.stack([t[name] for t in ts]) for name in ARRAY_FIELDS}
        if all('map_features' in t for t in ts):
            arrays['map_features'] = np.stack([t['map_features'] for t in ts])
        meta = {'format': FORMAT_NAME, 'format_version': FORMAT_VERSION, 'episode_id': current.episode_id,
                'run': self.run, 'complete': complete, 'reason': reason, 'n_agents': ts[0]['n_agents'],
                'n_actions': ts[0]['n_actions'], 'has_policy_probs': all(t['has_policy_probs'] for t in ts),
                'source': self.source, 'created': datetime.datetime.now().isoformat(timespec='seconds'),
                **{k: v for k, v in self.mission_info.items() if k in ('seed', 'scenario')}}
        return Episode(arrays, meta)


# ---- files -----------------------------------------------------------------------------------------

def episode_filename(episode: Episode) -> str:
    return f"{episode.meta['run']}-{int(episode.meta['episode_id']):06d}.npz"


def write_dataset_info(root) -> pathlib.Path:
    """dataset.json (format, version, fields) in `root`, if not there yet."""
    path = pathlib.Path(root) / 'dataset.json'
    if not path.exists():
        with atomic_write(path, 'w') as f:
            json.dump({'format': FORMAT_NAME, 'format_version': FORMAT_VERSION, 'arrays': list(ARRAY_FIELDS),
                       'doc': 'uav_ipp_train.data.episode_dataset'}, f, indent=1)
    return path


def write_episode(root, episode: Episode) -> pathlib.Path:
    """Write one episode into dataset folder `root` atomically; returns its path (never overwrites)."""
    root = pathlib.Path(root)
    path = root / episode_filename(episode)
    counter = 1
    while path.exists():
        path = root / f'{path.stem.split("~")[0]}~{counter}.npz'
        counter += 1
    with atomic_write(path) as f:
        np.savez_compressed(f, meta=np.array(json.dumps(episode.meta)), **episode.arrays)
    return path


def read_episode(path) -> Episode:
    """Load and check one episode file; raises EpisodeFormatError saying what is wrong."""
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in (*ARRAY_FIELDS, 'meta') if name not in data.files]
            if missing:
                raise EpisodeFormatError(f'{path}: missing arrays {missing}')
            arrays = {name: data[name] for name in ARRAY_FIELDS}
            if OPTIONAL_ARRAY in data.files:
                arrays[OPTIONAL_ARRAY] = data[OPTIONAL_ARRAY]
            meta = json.loads(str(data['meta']))
    except EpisodeFormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise EpisodeFormatError(f'{path}: unreadable episode file ({type(exc).__name__}: {exc})') from None
    if meta.get('format') != FORMAT_NAME or meta.get('format_version') != FORMAT_VERSION:
        raise EpisodeFormatError(f"{path}: format {meta.get('format')!r} v{meta.get('format_version')}, "
                                 f'expected {FORMAT_NAME!r} v{FORMAT_VERSION}')
    t_steps = arrays['actions'].shape[0] if arrays['actions'].ndim == 2 else -1
    n, a = int(meta.get('n_agents', -1)), int(meta.get('n_actions', -1))
    expected = {'actions': (t_steps, n), 'action_masks': (t_steps, n, a), 'policy_probs': (t_steps, n, a),
                'rewards': (t_steps,), 'remaining_budget': (t_steps, n), 'terminated': (t_steps,),
                'truncated': (t_steps,), 'steps': (t_steps,), 'stamps': (t_steps,)}
    if t_steps < 1:
        raise EpisodeFormatError(f'{path}: no transitions')
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise EpisodeFormatError(f'{path}: {name} has shape {arrays[name].shape}, expected {shape}')
    if arrays['actor_inputs'].shape[:2] != (t_steps, n) or arrays['state'].shape[:1] != (t_steps,):
        raise EpisodeFormatError(f'{path}: actor_inputs / state do not have {t_steps} steps x {n} agents')
    return Episode(arrays, meta)


class EpisodeDataset:
    """The episodes of a dataset folder, in file-name order (run, then episode id).

    Unreadable or inconsistent files are logged, listed in `skipped` as (path, reason), and skipped.
    Incomplete episodes are skipped too unless include_incomplete."""

    def __init__(self, root, include_incomplete: bool = False):
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f'episode dataset {self.root}: no such folder')
        self.include_incomplete = include_incomplete
        self.skipped: list[tuple[str, str]] = []

    @property
    def files(self) -> list[pathlib.Path]:
        return sorted(p for p in self.root.glob('*.npz') if not p.name.startswith('.'))

    def __iter__(self) -> Iterator[Episode]:
        self.skipped = []
        for path in self.files:
            try:
                episode = read_episode(path)
            except EpisodeFormatError as exc:
                logger.warning('skipping episode file: %s', exc)
                self.skipped.append((str(path), str(exc)))
                continue
            if not episode.complete and not self.include_incomplete:
                self.skipped.append((str(path), f"incomplete: {episode.meta.get('reason')}"))
                continue
            yield episode

    def episodes(self) -> list[Episode]:
        return list(self)


def episode_batch_arrays(episodes: Iterable[Episode]) -> dict:
    """The fields of `coma.EpisodeBatch` for equal-length episodes: states (B, T, *C), planes
    (B, T, N, *S), map_features (B, T, N, *F) when every episode has them (ADR policies) else None, masks,
    actions (int64), rewards, dones (B, T)."""
    episodes = list(episodes)
    if not episodes:
        raise ValueError('no episodes')
    lengths = {e.length for e in episodes}
    if len(lengths) != 1:
        raise ValueError(f'episodes of different lengths {sorted(lengths)}: batch equal lengths together')
    return {'states': np.stack([e['state'] for e in episodes]),
            'planes': np.stack([e['actor_inputs'] for e in episodes]),
            'map_features': (np.stack([e['map_features'] for e in episodes])
                             if all('map_features' in e.arrays for e in episodes) else None),
            'masks': np.stack([e['action_masks'] for e in episodes]),
            'actions': np.stack([e['actions'] for e in episodes]).astype(np.int64),
            'rewards': np.stack([e['rewards'] for e in episodes]),
            'dones': np.stack([e.dones for e in episodes])}


def episodes_from_bag(bag, topic: str = TRANSITIONS_TOPIC,
                      keep_incomplete: bool = False) -> tuple[list[Episode], EpisodeAssembler]:
    """Episodes from the Transition messages recorded in a bag (and the assembler, for its counts)."""
    from uav_ipp_train.data.bag_io import BagReader

    reader = BagReader(bag)
    assembler = EpisodeAssembler(run=pathlib.Path(bag).name, source=f'bag:{topic}', keep_incomplete=keep_incomplete)
    episodes: list[Episode] = []
    with reader:
        for message, msg in reader.decoded(
                [t for t in reader.topics if t in (topic, '/mission/state')]):
            if message.topic == '/mission/state':
                assembler.mission_info.update(seed=int(msg.seed), scenario=str(msg.scenario))
            else:
                episodes += assembler.add(msg)
    episodes += assembler.close('bag ended')
    return episodes, assembler
