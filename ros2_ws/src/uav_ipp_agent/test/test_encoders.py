"""Tests of the inference-side ADR encoders (no training code imported)."""

import zipfile

import numpy as np
import pytest
import torch

from uav_ipp_agent.atomic_files import atomic_write
from uav_ipp_agent.encoders import (
    AutoEncoderMapEncoder,
    ConvAutoEncoder,
    EncoderArtifactError,
    InterpolationEncoder,
    PCAEncoder,
    area_resize,
    boundary_density,
    load_encoder,
    read_artifact,
)

torch.set_num_threads(1)
INPUT_SHAPE = (3, 64, 64)


def random_maps(n, shape=INPUT_SHAPE, seed=0):
    return np.random.default_rng(seed).random((n, *shape), dtype=np.float32)


def make_pca(n_components=121, downsample_size=32, seed=0):
    rng = np.random.default_rng(seed)
    n_features = downsample_size ** 2
    # Orthonormal rows per channel, as a fitted PCA has.
    components = np.stack([np.linalg.qr(rng.standard_normal((n_features, n_components)))[0].T
                           for _ in range(INPUT_SHAPE[0])])
    return PCAEncoder(INPUT_SHAPE, components, rng.random((INPUT_SHAPE[0], n_features)), downsample_size)


def make_ae(kind='ae', tied_weights=False, seed=0):
    torch.manual_seed(seed)
    return AutoEncoderMapEncoder(kind, INPUT_SHAPE, ConvAutoEncoder(INPUT_SHAPE[0], 32, 64, tied_weights=tied_weights))


ENCODER_FACTORIES = {'none': lambda: InterpolationEncoder(INPUT_SHAPE), 'pca': make_pca, 'ae': make_ae,
                     'uae': lambda: make_ae('uae')}
EXPECTED_OUTPUT = {'none': (3, 11, 11), 'pca': (3, 11, 11), 'ae': (64,), 'uae': (64,)}


def test_area_resize_matches_cv2_inter_area():
    cv2 = pytest.importorskip('cv2')
    image = np.random.default_rng(1).random((493, 493), dtype=np.float32)
    for size in (11, 29, 32):
        expected = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(area_resize(torch.from_numpy(image), size).numpy(), expected, atol=1e-5)


def test_area_resize_preserves_mean_and_constant_maps():
    maps = torch.full((2, 3, 50, 50), 0.3)
    np.testing.assert_allclose(area_resize(maps, 11).numpy(), 0.3, atol=1e-6)
    noise = torch.rand(1, 1, 55, 55)
    assert abs(area_resize(noise, 11).mean() - noise.mean()) < 1e-5


@pytest.mark.parametrize('kind', sorted(ENCODER_FACTORIES))
def test_shapes_types_and_determinism(kind):
    encoder = ENCODER_FACTORIES[kind]()
    maps = random_maps(5)
    assert encoder.kind == kind and encoder.input_shape == INPUT_SHAPE
    assert encoder.output_shape == EXPECTED_OUTPUT[kind]
    batch = encoder.encode(maps)
    assert isinstance(batch, np.ndarray) and batch.shape == (5, *encoder.output_shape) and batch.dtype == np.float32
    single = encoder.encode(maps[2])
    assert single.shape == encoder.output_shape
    np.testing.assert_allclose(single, batch[2], atol=1e-5)
    as_torch = encoder.encode(torch.from_numpy(maps))
    assert isinstance(as_torch, torch.Tensor) and not as_torch.requires_grad
    np.testing.assert_array_equal(as_torch.numpy(), batch)
    np.testing.assert_array_equal(encoder.encode(maps), batch)


def test_none_encoder_is_area_interpolation_to_planning_grid():
    maps = np.zeros((1, *INPUT_SHAPE), np.float32)
    maps[0, 0, :32] = 1.0  # top half
    out = InterpolationEncoder(INPUT_SHAPE).encode(maps)[0, 0]
    assert out[0].min() == 1.0 and out[-1].max() == 0.0
    np.testing.assert_allclose(out.mean(), 0.5, atol=1e-6)


def test_pca_encode_is_projection_of_downsampled_centred_maps():
    encoder = make_pca(n_components=16, downsample_size=32)
    maps = random_maps(3)
    flat = area_resize(torch.from_numpy(maps), 32).flatten(2).numpy() - encoder.mean.numpy()
    expected = np.einsum('bcd,ckd->bck', flat, encoder.components.numpy()).reshape(3, 3, 4, 4)
    np.testing.assert_allclose(encoder.encode(maps), expected, atol=1e-4)
    assert make_pca(n_components=10).output_shape == (3, 10)  # not a square: flat per channel


def test_whitened_pca_divides_scores_and_round_trips(tmp_path):
    raw = make_pca()
    scale = np.random.default_rng(3).uniform(0.5, 4.0, (INPUT_SHAPE[0], 121)).astype(np.float32)
    whitened = PCAEncoder(INPUT_SHAPE, raw.components.numpy(), raw.mean.numpy(), 32, score_scale=scale)
    maps = random_maps(4)
    expected = raw.encode(maps).reshape(4, INPUT_SHAPE[0], 121) / scale
    np.testing.assert_allclose(whitened.encode(maps).reshape(4, INPUT_SHAPE[0], 121), expected, rtol=1e-5, atol=1e-6)
    loaded = load_encoder(whitened.save(tmp_path / 'w.npz'))
    np.testing.assert_array_equal(loaded.encode(maps), whitened.encode(maps))
    assert loaded.metadata['config']['whitened'] and not raw.metadata['config']['whitened']
    np.testing.assert_array_equal(load_encoder(raw.save(tmp_path / 'raw.npz')).encode(maps), raw.encode(maps))
    with pytest.raises(ValueError, match='score_scale'):
        PCAEncoder(INPUT_SHAPE, raw.components.numpy(), raw.mean.numpy(), 32, score_scale=np.zeros_like(scale))


def test_wrong_input_shape_is_refused_with_clear_message():
    with pytest.raises(ValueError, match=r'expects maps of shape \(B, 3, 64, 64\)'):
        InterpolationEncoder(INPUT_SHAPE).encode(np.zeros((2, 3, 32, 32), np.float32))


def test_tied_weights_share_encoder_weights():
    untied, tied = make_ae(tied_weights=False), make_ae(tied_weights=True)
    count = lambda encoder: sum(p.numel() for p in encoder.network.parameters())  # noqa: E731
    assert count(tied) < count(untied)
    assert tied.network(torch.rand(2, 3, 32, 32)).shape == (2, 3, 32, 32)


@pytest.mark.parametrize('kind', sorted(ENCODER_FACTORIES))
def test_save_load_roundtrip(kind, tmp_path):
    encoder = ENCODER_FACTORIES[kind]()
    encoder.fit_info = {'data_sha256': 'abc', 'preset': 'cpu', 'heldout_recon_mse': 0.01}
    path = encoder.save(tmp_path / f'{kind}.npz')
    loaded = load_encoder(path, expected_kind=kind, expected_input_shape=INPUT_SHAPE)
    maps = random_maps(2)
    np.testing.assert_array_equal(loaded.encode(maps), encoder.encode(maps))
    metadata, _ = read_artifact(path)
    assert metadata['kind'] == kind and metadata['output_shape'] == list(EXPECTED_OUTPUT[kind])
    assert metadata['fit']['data_sha256'] == 'abc' and 'numpy' in metadata['library_versions']
    assert metadata['library_versions']['cpu']   # the machine too: kernels are chosen per CPU
    assert not [p for p in tmp_path.iterdir() if p.name.endswith('.tmp')]


def test_loader_refuses_wrong_kind_and_shape(tmp_path):
    path = make_pca().save(tmp_path / 'pca.npz')
    with pytest.raises(EncoderArtifactError, match="is a 'pca' encoder, expected 'ae'"):
        load_encoder(path, expected_kind='ae')
    with pytest.raises(EncoderArtifactError, match=r'takes maps of shape \(3, 64, 64\), expected \(3, 493, 493\)'):
        load_encoder(path, expected_input_shape=(3, 493, 493))


def test_loader_refuses_corrupted_truncated_and_tampered_artifacts(tmp_path):
    path = make_ae().save(tmp_path / 'ae.npz')
    raw = path.read_bytes()

    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0xFF
    (tmp_path / 'flipped.npz').write_bytes(bytes(flipped))
    (tmp_path / 'truncated.npz').write_bytes(raw[: len(raw) // 3])
    for name in ('flipped.npz', 'truncated.npz'):
        with pytest.raises(EncoderArtifactError, match='corrupted'):
            load_encoder(tmp_path / name)

    # A well-formed archive whose weights were changed after saving: caught by the recorded checksum.
    with np.load(path) as archive:
        arrays = {name: archive[name] for name in archive.files}
    weight_name = next(name for name in arrays if name.startswith('w/'))
    arrays[weight_name] = arrays[weight_name] + 1.0
    np.savez(tmp_path / 'tampered.npz', **arrays)
    with pytest.raises(EncoderArtifactError, match='do not match the checksum'):
        load_encoder(tmp_path / 'tampered.npz')

    with zipfile.ZipFile(tmp_path / 'plain.npz', 'w') as archive:
        archive.writestr('x.npy', b'not an encoder')
    with pytest.raises(EncoderArtifactError, match='corrupted or not an encoder artifact'):
        load_encoder(tmp_path / 'plain.npz')
    with pytest.raises(EncoderArtifactError, match='does not exist'):
        load_encoder(tmp_path / 'missing.npz')


def test_atomic_write_keeps_old_file_when_writer_fails(tmp_path):
    path = tmp_path / 'artifact.bin'
    path.write_bytes(b'old')
    with pytest.raises(RuntimeError):
        with atomic_write(path) as f:
            f.write(b'partial')
            raise RuntimeError('crash mid-write')
    assert path.read_bytes() == b'old'
    assert [p.name for p in tmp_path.iterdir()] == ['artifact.bin']


def test_boundary_density():
    uniform = np.zeros((4, 4))
    half = np.zeros((4, 4))
    half[:, 2:] = 1.0
    checker = np.indices((4, 4)).sum(axis=0) % 2
    np.testing.assert_allclose(boundary_density(np.stack([uniform, half, checker])), [0.0, 4 / 24, 1.0])


@pytest.mark.parametrize('kind', ['pca', 'pca_whitened', 'ae', 'ae_tied'])
def test_torch_free_encoding_of_resampled_maps_equals_the_torch_path(kind):
    if kind.startswith('pca'):
        encoder = make_pca()
        if kind == 'pca_whitened':
            scale = np.random.default_rng(3).uniform(0.5, 4.0, (INPUT_SHAPE[0], 121)).astype(np.float32)
            encoder = PCAEncoder(INPUT_SHAPE, encoder.components.numpy(), encoder.mean.numpy(), 32, score_scale=scale)
    else:
        encoder = make_ae(tied_weights=kind == 'ae_tied')
    for n in (1, 5):
        maps = np.random.default_rng(n).random((n, INPUT_SHAPE[0], 32, 32), dtype=np.float32)
        torch_features = encoder.encode_resampled(torch.from_numpy(maps)).numpy()
        numpy_features = encoder.encode_resampled(maps)
        assert isinstance(numpy_features, np.ndarray) and numpy_features.dtype == np.float32
        np.testing.assert_allclose(numpy_features, torch_features, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(encoder.encode_resampled(maps[0]), torch_features[0], rtol=1e-4, atol=1e-5)


def test_torch_free_autoencoder_features_follow_the_weights_it_is_trained_to():
    encoder = make_ae()
    maps = np.random.default_rng(0).random((3, INPUT_SHAPE[0], 32, 32), dtype=np.float32)
    before = encoder.encode_resampled(maps)
    with torch.no_grad():
        for parameter in encoder.network.parameters():
            parameter.mul_(1.1)                           # in place, as an optimizer step writes
    after = encoder.encode_resampled(maps)
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, encoder.encode_resampled(torch.from_numpy(maps)).numpy(), rtol=1e-4, atol=1e-5)
