"""Tests of encoder fitting, the map dataset, the fitting CLI and the adaptive selection rule."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from uav_ipp_agent.encoders import ConvAutoEncoder, load_encoder
from uav_ipp_train.adr import map_dataset
from uav_ipp_train.adr.encoder_fitting import (
    AdversarialEraser,
    MapDiscriminator,
    discriminator_loss,
    downsample_maps,
    fit_encoder,
    fit_pca,
    generator_loss,
    resolve_preset,
    train_autoencoder,
)
from uav_ipp_train.adr.encoder_selection import (
    ScenarioComplexity,
    SelectionRule,
    measure_complexity,
    select_encoder,
    split_by_scenario,
    write_choices_json,
)
from uav_ipp_train.adr.fit_encoder_cli import main as fit_cli_main
from uav_ipp_train.adr.map_dataset import (
    SYNTHETIC_SCENARIOS,
    MapDataset,
    collect_maps,
    synthetic_map_source,
    synthetic_truth_map,
)

torch.set_num_threads(1)


def scenario_truth_maps(n, grid_size=64, seed=0):
    """Binary single-channel maps of the paper's three scenarios: sharp, structured, non-linear."""
    rng = np.random.default_rng(seed)
    return np.stack([synthetic_truth_map(rng, SYNTHETIC_SCENARIOS[i % 3], grid_size)[None] for i in range(n)])


def smooth_maps(n, grid_size=64, coarse=3, seed=0):
    """Low-frequency fields in [0.35, 0.65]: almost nothing beyond the planning grid."""
    rng = np.random.default_rng(seed)
    noise = torch.from_numpy(rng.standard_normal((n, 1, coarse, coarse)).astype(np.float32))
    fields = F.interpolate(noise, size=(grid_size, grid_size), mode='bicubic', align_corners=False)
    return (0.5 + 0.15 * torch.tanh(fields)).numpy()


# ---- PCA --------------------------------------------------------------------------------------------------------
def svd_pca(flat, k):
    mean = flat.mean(axis=0)
    _, singular_values, vt = np.linalg.svd(flat - mean, full_matrices=False)
    variance = singular_values ** 2
    return mean, vt[:k], variance[:k] / variance.sum()


def assert_same_subspace_up_to_sign(components, expected):
    signs = np.sign(np.sum(components * expected, axis=1, keepdims=True))
    np.testing.assert_allclose(components * signs, expected, atol=2e-3)


def test_pca_single_batch_equals_full_svd_pca():
    maps = np.random.default_rng(0).random((60, 2, 16, 16), dtype=np.float32) ** 3
    preset = resolve_preset('cpu', downsample_size=8, heldout_fraction=0.0, pca_batch_size=1000)
    encoder = fit_pca(maps, preset=preset, n_components=9, progress=False)
    small, _ = downsample_maps(maps, 8)
    for channel in range(2):
        mean, components, ratio = svd_pca(small[:, channel].reshape(60, -1).astype(np.float64), 9)
        np.testing.assert_allclose(encoder.mean[channel].numpy(), mean, atol=1e-5)
        assert_same_subspace_up_to_sign(encoder.components[channel].numpy(), components)
        np.testing.assert_allclose(encoder.explained_variance_ratio[channel], ratio, atol=1e-5)
    assert encoder.output_shape == (2, 3, 3)


def test_pca_fitted_batch_by_batch_equals_svd_on_low_rank_data():
    rng = np.random.default_rng(1)
    basis = np.linalg.qr(rng.standard_normal((64, 6)))[0].T * np.array([6, 5, 4, 3, 2, 1])[:, None]
    flat = 0.5 + 0.05 * rng.standard_normal((200, 6)) @ basis  # exact rank 6 around a mean
    maps = flat.reshape(200, 1, 8, 8).astype(np.float32)
    preset = resolve_preset('cpu', downsample_size=8, heldout_fraction=0.0, pca_batch_size=40)
    encoder = fit_pca(maps, preset=preset, n_components=6, progress=False)  # 5 batches of 40
    mean, components, ratio = svd_pca(flat, 6)
    assert_same_subspace_up_to_sign(encoder.components[0].numpy(), components)
    np.testing.assert_allclose(encoder.explained_variance_ratio[0], ratio, atol=1e-4)
    np.testing.assert_allclose(encoder.reconstruct(maps).numpy(), maps, atol=1e-4)


def test_fitted_pca_scores_are_whitened_unless_told_otherwise():
    maps = np.random.default_rng(2).random((120, 2, 16, 16), dtype=np.float32) ** 3
    preset = resolve_preset('cpu', downsample_size=8, heldout_fraction=0.0, pca_batch_size=1000)
    whitened = fit_pca(maps, preset=preset, n_components=9, progress=False)
    raw = fit_pca(maps, preset=dataclasses.replace(preset, pca_whiten=False), n_components=9, progress=False)
    scores = whitened.encode(maps).reshape(120, 2, 9)
    np.testing.assert_allclose(scores.std(axis=0, ddof=1), 1.0, atol=1e-3)   # unit variance on the fit maps
    raw_std = raw.encode(maps).reshape(120, 2, 9).std(axis=0, ddof=1)
    assert raw.score_scale is None
    np.testing.assert_allclose(whitened.score_scale.numpy(), raw_std, rtol=1e-3)  # the scale is the raw std
    np.testing.assert_allclose(whitened.reconstruct(maps).numpy(), raw.reconstruct(maps).numpy(), atol=1e-5)


def test_fits_are_the_same_bits_whatever_the_callers_thread_settings():
    """A fit runs on its preset's threads (1 by default, recorded), not the caller's: PCA's SVDs and the
    autoencoders' gradients both differ in their last bits between 1 and 2 threads otherwise."""
    from threadpoolctl import threadpool_limits
    maps = np.random.default_rng(4).random((240, 2, 64, 64), dtype=np.float32) ** 3
    preset = resolve_preset('cpu', downsample_size=32, pca_batch_size=100, ae_epochs=2, ae_batch_size=16)
    before = torch.get_num_threads()
    fits = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with threadpool_limits(limits=threads):
            pca = fit_pca(maps, preset=preset, n_components=40, progress=False)
            ae = train_autoencoder(maps, preset=preset, seed=0, progress=False)
            assert torch.get_num_threads() == threads   # the caller's setting is back
        fits.append((pca, ae))
    torch.set_num_threads(before)
    (pca1, ae1), (pca2, ae2) = fits
    assert torch.equal(pca1.components, pca2.components) and torch.equal(pca1.mean, pca2.mean)
    for a, b in zip(ae1.network.state_dict().values(), ae2.network.state_dict().values()):
        assert torch.equal(a, b)
    assert pca1.fit_info['preset']['threads'] == ae1.fit_info['preset']['threads'] == 1


# ---- autoencoders -----------------------------------------------------------------------------------------------
def test_autoencoder_training_lowers_loss_and_is_seeded():
    maps = scenario_truth_maps(48)
    preset = resolve_preset('cpu', downsample_size=16, ae_epochs=10, ae_batch_size=8)
    first = train_autoencoder(maps, preset=preset, seed=3, progress=False)
    losses = first.fit_info['history']['train_loss']
    assert losses[-1] < 0.8 * losses[0]
    again = train_autoencoder(maps, preset=preset, seed=3, progress=False)
    for a, b in zip(first.network.state_dict().values(), again.network.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize('loss, tied', [('bce', True), ('mse', False)])
def test_autoencoder_variants_train(loss, tied):
    preset = resolve_preset('cpu', downsample_size=16, ae_epochs=3, ae_batch_size=16, ae_loss=loss,
                            ae_tied_weights=tied, ae_weight_decay=1e-4)
    encoder = train_autoencoder(scenario_truth_maps(32), preset=preset, progress=False)
    losses = encoder.fit_info['history']['train_loss']
    assert encoder.network.tied_weights is tied and losses[-1] < losses[0]


@pytest.mark.parametrize('objective', ['gan'])   # worst_erasure: bench/bench_uae.py compares the two
def test_uae_reconstructs_erased_maps_better_than_plain_ae(objective):
    maps = scenario_truth_maps(180)
    preset = resolve_preset('cpu', downsample_size=16, ae_epochs=50, ae_batch_size=32, heldout_fraction=0.2,
                            uae_erase_fraction=(0.15, 0.35), uae_objective=objective)
    ae = train_autoencoder(maps, preset=preset, seed=0, progress=False)
    uae = train_autoencoder(maps, adversarial=True, preset=preset, seed=0, progress=False)
    # Both scored on the same fixed held-out erasures.
    ae_erased, uae_erased = (e.fit_info['heldout_erased_recon_mse'] for e in (ae, uae))
    assert uae.kind == 'uae' and uae_erased < 0.7 * ae_erased, (uae_erased, ae_erased)
    assert ('discriminator_loss' in uae.fit_info['history']) == (objective == 'gan')


def test_the_discriminator_learns_to_tell_real_maps_from_reconstructions():
    """Eq. 15's inner max: against a fixed (untrained, so blurry) generator, D's loss falls and it separates the
    real toy maps from their reconstructions."""
    data = torch.from_numpy(downsample_maps(scenario_truth_maps(64), 16)[0])
    torch.manual_seed(0)
    generator = ConvAutoEncoder(1, 16)
    discriminator = MapDiscriminator(1, 16)
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=2e-3, betas=(0.5, 0.999))
    with torch.no_grad():
        fake = torch.sigmoid(generator(data))
    losses = []
    for _ in range(60):
        loss = discriminator_loss(discriminator, data, fake)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    with torch.no_grad():
        accuracy = 0.5 * ((discriminator(data) > 0).float().mean() + (discriminator(fake) < 0).float().mean())
    assert losses[-1] < 0.5 * losses[0] and accuracy > 0.9, (losses[0], losses[-1], float(accuracy))


def test_the_generator_loss_is_reconstruction_plus_the_weighted_adversarial_term():
    data = torch.from_numpy(downsample_maps(scenario_truth_maps(16), 16)[0])
    torch.manual_seed(1)
    generator, discriminator = ConvAutoEncoder(1, 16), MapDiscriminator(1, 16)
    erased = data.clone()
    erased[:, :, 4:10, 4:10] = 0.5
    preset = resolve_preset('cpu', uae_adversarial_weight=0.3)
    parts = generator_loss(generator, discriminator, data, erased, preset)
    torch.testing.assert_close(parts['total'], parts['reconstruction'] + 0.3 * parts['adversarial'])
    assert parts['reconstruction'] > 0 and parts['adversarial'] > 0
    generator.zero_grad()
    parts['adversarial'].backward()                     # the adversarial term trains the generator too
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in generator.parameters())
    without = generator_loss(generator, discriminator, data, erased, resolve_preset('cpu', uae_adversarial_weight=0.0))
    torch.testing.assert_close(without['total'], without['reconstruction'])


def test_eraser_picks_worst_candidate_and_respects_area():
    eraser = AdversarialEraser(8, (0.1, 0.4), 0.5, torch.Generator().manual_seed(0))
    masks = eraser.random_masks(200, 32)
    area = masks.mean(dim=(1, 2, 3))
    assert masks.shape == (200, 1, 32, 32) and area.min() > 0.05 and area.max() < 0.5

    class ErrorsWhereErased(torch.nn.Module):  # reconstruction = input: the error grows with the erased area
        in_channels = 1

        def forward(self, x):
            return torch.logit(x.clamp(1e-4, 1 - 1e-4))

    make_eraser = lambda: AdversarialEraser(8, (0.1, 0.4), 0.5, torch.Generator().manual_seed(1))  # noqa: E731
    erased = make_eraser().worst_case(ErrorsWhereErased(), torch.zeros(4, 1, 32, 32), 'mse')
    replay = make_eraser().random_masks(32, 32).view(8, 4, 1, 32, 32)  # the same 8 candidates per image
    largest = replay.mean(dim=(2, 3, 4)).max(dim=0).values
    torch.testing.assert_close((erased == 0.5).float().mean(dim=(1, 2, 3)), largest)


# ---- dataset ----------------------------------------------------------------------------------------------------
def test_dataset_append_reopen_and_iterate(tmp_path):
    maps = np.random.default_rng(0).random((11, 2, 8, 8), dtype=np.float32)
    dataset = MapDataset.create(tmp_path / 'maps', (2, 8, 8), chunk_size=4, seed=5)
    dataset.append(maps[:3], 'strip')
    dataset.append(maps[3:10], ['corner'] * 7)  # crosses two chunk boundaries
    dataset.append(maps[10], 'strip')
    reopened = MapDataset.open(tmp_path / 'maps')
    assert len(reopened) == 11 and reopened.shape == (11, 2, 8, 8) and reopened.seed == 5
    assert reopened.scenario_counts() == {'strip': 4, 'corner': 7}
    np.testing.assert_array_equal(reopened.read(np.arange(11)), maps)
    np.testing.assert_array_equal(reopened.read([9, 1, 5]), maps[[9, 1, 5]])
    batches = list(reopened.iter_batches(4, shuffle=True, rng=np.random.default_rng(0)))
    assert [len(b) for b in batches] == [4, 4, 3]
    np.testing.assert_array_equal(np.sort(np.concatenate(batches).ravel()), np.sort(maps.ravel()))
    with pytest.raises(PermissionError):
        reopened.append(maps[:1], 'strip')
    with pytest.raises(ValueError, match='do not fit'):
        MapDataset.open(tmp_path / 'maps', 'a').append(np.zeros((1, 2, 9, 9)), 'strip')
    with pytest.raises(FileExistsError):
        MapDataset.create(tmp_path / 'maps', (2, 8, 8))


def test_dataset_crash_during_append_keeps_committed_maps(tmp_path, monkeypatch):
    maps = np.random.default_rng(1).random((6, 1, 8, 8), dtype=np.float32)
    dataset = MapDataset.create(tmp_path / 'maps', (1, 8, 8), chunk_size=4)
    dataset.append(maps[:3], 'strip')

    def crash(*args, **kwargs):
        raise OSError('power cut before the metadata commit')

    monkeypatch.setattr(map_dataset, 'atomic_write', crash)
    with pytest.raises(OSError):
        dataset.append(np.ones((5, 1, 8, 8), np.float32), 'corner')  # rows written, a new chunk created
    monkeypatch.undo()

    reopened = MapDataset.open(tmp_path / 'maps', 'a')
    assert len(reopened) == 3 and reopened.labels == ['strip'] * 3
    np.testing.assert_array_equal(reopened.read(range(3)), maps[:3])
    reopened.append(maps[3:], 'corner')  # the uncommitted rows and leftover chunk are simply overwritten
    np.testing.assert_array_equal(MapDataset.open(tmp_path / 'maps').read(range(6)), maps)


def test_collect_maps_from_a_source_and_append(tmp_path):
    source = synthetic_map_source(np.random.default_rng(0), 10, grid_size=32)
    dataset = collect_maps(source, tmp_path / 'maps', max_maps=7, commit_every=3, chunk_size=4, seed=0,
                           progress=False)
    assert len(dataset) == 7 and dataset.map_shape == (3, 32, 32)
    assert dataset.labels[:4] == list(SYNTHETIC_SCENARIOS)
    values = dataset.read(range(7))
    assert values.min() >= 0.0 and values.max() <= 1.0
    batch_item = [(np.zeros((2, 3, 32, 32), np.float32), 'clusters')]
    assert len(collect_maps(batch_item, tmp_path / 'maps', progress=False)) == 9


# ---- CLI --------------------------------------------------------------------------------------------------------
def test_fit_cli_writes_loadable_artifact_and_tensorboard_logs(tmp_path, capsys):
    collect_maps(synthetic_map_source(np.random.default_rng(0), 24, grid_size=32), tmp_path / 'maps',
                 progress=False)
    common = ['--dataset', str(tmp_path / 'maps'), '--downsample-size', '16', '--no-progress']
    assert fit_cli_main(['--kind', 'pca', '--out', str(tmp_path / 'pca.npz'), '--components', '9',
                         '--log-dir', str(tmp_path / 'tb-pca'), *common]) == 0
    assert fit_cli_main(['--kind', 'ae', '--out', str(tmp_path / 'ae.npz'), '--epochs', '2', '--batch-size', '8',
                         '--threads', '2', '--log-dir', str(tmp_path / 'tb-ae'), *common]) == 0
    pca = load_encoder(tmp_path / 'pca.npz', expected_kind='pca', expected_input_shape=(3, 32, 32))
    ae = load_encoder(tmp_path / 'ae.npz', expected_kind='ae')
    assert pca.output_shape == (3, 3, 3) and ae.output_shape == (64,)
    assert len(pca.fit_info['data_sha256']) == 64 and pca.fit_info['preset']['name'] == 'cpu'
    assert len(ae.fit_info['history']['train_loss']) == 2
    assert ae.fit_info['preset']['threads'] == 2 and pca.fit_info['preset']['threads'] == 1   # recorded
    assert list((tmp_path / 'tb-ae').glob('events.out.tfevents.*'))
    assert list((tmp_path / 'tb-pca').glob('events.out.tfevents.*'))
    assert '"kind": "ae"' in capsys.readouterr().out


def test_fit_encoder_none_needs_no_data_pass():
    encoder = fit_encoder('none', np.zeros((1, 3, 64, 64), np.float32))
    assert encoder.output_shape == (3, 11, 11)


# ---- selection --------------------------------------------------------------------------------------------------
def test_selector_picks_none_for_smooth_and_pca_for_structured_maps(tmp_path):
    smooth, structured = smooth_maps(160), scenario_truth_maps(160)
    choices = {}
    for name, maps in (('smooth', smooth), ('structured', structured)):
        complexity = measure_complexity(maps[130:], fit_maps=maps[:130], scenario=name, k_components=121)
        choices[name] = select_encoder(complexity)
    assert choices['smooth'].kind == 'none', choices['smooth'].reason
    assert choices['structured'].kind in ('pca', 'ae'), choices['structured'].reason
    structured_numbers = choices['structured'].complexity
    assert structured_numbers.pca_heldout_mse < structured_numbers.none_heldout_mse
    write_choices_json(choices, tmp_path / 'choices.json')
    stored = json.loads((tmp_path / 'choices.json').read_text())
    assert stored['smooth']['kind'] == 'none' and 'none_heldout_mse' in stored['smooth']['complexity']


def complexity(**numbers):
    base = dict(scenario='s', n_fit_maps=100, n_heldout_maps=20, downsample_size=32, k_components=121,
                explained_variance_at_k=0.95, boundary_density=0.05, none_heldout_mse=0.02, pca_heldout_mse=0.01)
    return ScenarioComplexity(**{**base, **numbers})


def test_selection_rule_on_measured_numbers():
    assert select_encoder(complexity()).kind == 'pca'
    assert select_encoder(complexity(pca_heldout_mse=0.018)).kind == 'none'  # within 15 %: cheaper wins
    assert select_encoder(complexity(ae_heldout_mse=0.004)).kind == 'ae'
    assert select_encoder(complexity(explained_variance_at_k=0.6)).kind == 'ae'  # recommend fitting one
    robust = complexity(ae_heldout_mse=0.004, uae_heldout_mse=0.0045, ae_heldout_erased_mse=0.05,
                        uae_heldout_erased_mse=0.01)
    assert select_encoder(robust).kind == 'ae'
    assert select_encoder(robust, SelectionRule(expect_missing_regions=True)).kind == 'uae'


def test_split_by_scenario_is_disjoint_and_seeded():
    labels = ['a'] * 10 + ['b'] * 5
    splits = split_by_scenario(labels, 0.2, seed=0)
    assert splits.keys() == {'a', 'b'} and len(splits['a'][1]) == 2 and len(splits['b'][1]) == 1
    for fit, heldout in splits.values():
        assert not set(fit) & set(heldout)
    assert all(np.array_equal(x, y) for x, y in zip(splits['a'], split_by_scenario(labels, 0.2, seed=0)['a']))
