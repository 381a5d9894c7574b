"""`train --encoder auto`: measure the training scenarios' map complexity, apply `select_encoder`'s rule, fit the
chosen encoder, and record the choice with its evidence.

1. Fly ``n_missions`` seeded collection missions of the training scenarios with the baseline planners
   (`map_collection.plan_missions`, `rollout_map_source`: the map channels an actor's encoder reads),
   ``maps_per_mission`` map sets each, area-downsampled at once to the encoders' 32 x 32;
2. missions alternate between a fit half and a held-out half (a mission's maps stay together);
3. fit a 121-component PCA on the fit half, measure the held-out complexity (`measure_complexity`), apply
   the rule (`select_encoder`); when it asks for an autoencoder, fit one on the fit half, measure again with
   it and apply the rule again, so the choice rests on a measured error;
4. save the chosen encoder for full-resolution maps (``encoder_auto.npz``; none for ``none``) and the
   evidence (``encoder_choice.json``: the choice, its reason, every number, the collection's size and
   seed) in the run folder. The trainer flies that encoder and copies the record into every policy
   artifact it exports (``info['encoder_choice']``); a resumed run reuses the record instead of choosing again.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.encoders import AutoEncoderMapEncoder, PCAEncoder, area_resize, map_encoder_input_shape
from uav_ipp_agent.mission import MissionConfig
from uav_ipp_sim.team_policies import BASELINE_PLANNERS
from uav_ipp_train.adr.encoder_fitting import fit_pca, resolve_preset, train_autoencoder
from uav_ipp_train.adr.encoder_selection import SelectionRule, measure_complexity, select_encoder
from uav_ipp_train.adr.map_collection import plan_missions, rollout_map_source, scenario_variants

CHOICE_FILE = 'encoder_choice.json'
ENCODER_FILE = 'encoder_auto.npz'


@dataclass
class AutoChoice:
    """What `choose_training_encoder` decided: the kind, its artifact ('' for none) and the evidence."""

    kind: str
    encoder_path: str
    record: dict[str, Any]


def collect_downsampled(config: MissionConfig, scenarios: Sequence[str], n_missions: int, maps_per_mission: int,
                        size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(maps (M, 4, size, size) float32, mission index (M,)) of seeded collection missions."""
    plans = plan_missions(n_missions, scenario_variants(scenarios), BASELINE_PLANNERS, maps_per_mission,
                          config.budget, config.n_agents, seed)
    maps, missions = [], []
    for k, (mission_maps, _) in enumerate(rollout_map_source(config, plans)):
        maps.append(area_resize(torch.from_numpy(mission_maps.astype(np.float32)), size).numpy())
        missions += [k] * len(mission_maps)
    return np.concatenate(maps), np.asarray(missions)


def _for_full_maps(encoder, grid_size: int):
    """The same fitted encoder, declared for full-resolution maps (it was fitted on downsampled ones)."""
    shape = map_encoder_input_shape(grid_size)
    if isinstance(encoder, PCAEncoder):
        return PCAEncoder(shape, encoder.components.numpy(), encoder.mean.numpy(), encoder.downsample_size,
                          encoder.explained_variance_ratio, encoder.fit_info,
                          None if encoder.score_scale is None else encoder.score_scale.numpy())
    return AutoEncoderMapEncoder(encoder.kind, shape, encoder.network, encoder.fit_info)


def choose_training_encoder(config: MissionConfig, scenarios: Sequence[str], out_dir: str | Path, *,
                            n_missions: int = 64, maps_per_mission: int = 4, seed: int = 0, preset: str = 'cpu',
                            rule: SelectionRule = SelectionRule(), progress: bool = False) -> AutoChoice:
    """Measure, choose, fit and record (module doc); reuses ``out_dir``'s record when one is there."""
    out_dir = Path(out_dir)
    record_path = out_dir / CHOICE_FILE
    if record_path.is_file():
        record = json.loads(record_path.read_text())
        return AutoChoice(record['kind'], str(out_dir / ENCODER_FILE) if record['kind'] != 'none' else '', record)
    started = time.perf_counter()
    fit_preset = resolve_preset(preset)
    size = fit_preset.downsample_size
    maps, missions = collect_downsampled(config, scenarios, n_missions, maps_per_mission, size, seed)
    fit, heldout = maps[missions % 2 == 0], maps[missions % 2 == 1]
    inner = dataclasses.replace(fit_preset, heldout_fraction=0.0, max_images=None)
    pca = fit_pca(fit, preset=inner, n_components=121, seed=seed, progress=progress)
    label = '+'.join(scenarios)
    complexity = measure_complexity(heldout, pca=pca, scenario=label, preset=inner, seed=seed)
    choice = select_encoder(complexity, rule)
    fitted = {'pca': pca}
    if choice.kind in ('ae', 'uae'):   # the rule asks for an autoencoder: fit one, decide on its measured error
        fitted[choice.kind] = train_autoencoder(fit, adversarial=choice.kind == 'uae', preset=inner, seed=seed,
                                                progress=progress)
        complexity = measure_complexity(heldout, pca=pca, scenario=label, preset=inner, seed=seed,
                                        autoencoders={choice.kind: fitted[choice.kind]})
        choice = select_encoder(complexity, rule)
    out_dir.mkdir(parents=True, exist_ok=True)
    encoder_path = ''
    if choice.kind != 'none':
        encoder_path = str(_for_full_maps(fitted[choice.kind], config.grid_size).save(out_dir / ENCODER_FILE))
    record = {'kind': choice.kind, 'choice': choice.to_dict(), 'scenarios': list(scenarios), 'n_missions': n_missions,
              'maps_per_mission': maps_per_mission, 'n_fit_maps': int(len(fit)), 'n_heldout_maps': int(len(heldout)),
              'seed': seed, 'preset': preset, 'seconds': time.perf_counter() - started}
    with atomic_write(record_path, 'w') as f:
        json.dump(record, f, indent=2)
    return AutoChoice(choice.kind, encoder_path, record)
