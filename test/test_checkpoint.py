"""Training checkpoints load with weights_only=True: plain data round-trips, code never runs."""

import numpy as np
import pytest
import torch

from skd_ros.nn.featnet import FeatNet, FeatNetConfig
from skd_ros.train.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from skd_ros.train.featnet_loop import FeatNetTrainConfig, train_featnet


class Planted:
    """Unpickling this writes a marker file: proof that a loader ran code from a checkpoint."""

    marker = None

    def __reduce__(self):
        return (open, (str(self.marker), 'w'))


def featnet_state() -> dict:
    """Return what the training loops save, after one Adam step (optimizer state populated)."""
    torch.manual_seed(0)
    net = FeatNet(FeatNetConfig())
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sum(p.sum() for p in net.parameters()).backward()
    opt.step()
    rng = np.random.default_rng(3)
    rng.random(5)
    return {
        'step': 7,
        'model': net.state_dict(),
        'optimizer': opt.state_dict(),
        'sampler_rng': rng.bit_generator.state,
        'torch_rng': torch.get_rng_state(),
        'generator': torch.Generator().manual_seed(5).get_state(),
        'best': float('-inf'),
        'config': {'lr': 1e-3, 'holdout': ['a', 'b'], 'out': ''},
    }


def test_a_training_state_round_trips_with_weights_only(tmp_path):
    state = featnet_state()
    save_checkpoint(state, tmp_path / 'checkpoint.pt')
    loaded = load_checkpoint(tmp_path / 'checkpoint.pt')
    assert loaded['step'] == 7 and loaded['config'] == state['config']
    assert loaded['best'] == float('-inf')
    for name, tensor in state['model'].items():
        torch.testing.assert_close(loaded['model'][name], tensor)
    net = FeatNet(FeatNetConfig())
    net.load_state_dict(loaded['model'])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    opt.load_state_dict(loaded['optimizer'])  # the Adam moments and step come back
    moments, saved = opt.state_dict()['state'], state['optimizer']['state']
    assert moments and moments.keys() == saved.keys()
    for key, values in moments.items():
        assert set(values) == {'step', 'exp_avg', 'exp_avg_sq'}
        for name, value in values.items():
            torch.testing.assert_close(value, saved[key][name])
            assert name == 'step' or value.abs().sum() > 0  # one Adam step: moments are set
    # The RNG streams continue where they were saved.
    rng = np.random.default_rng()
    rng.bit_generator.state = loaded['sampler_rng']
    expected = np.random.default_rng(3)
    expected.random(5)
    np.testing.assert_array_equal(rng.random(4), expected.random(4))
    torch.set_rng_state(loaded['torch_rng'])
    first = torch.rand(3)
    torch.set_rng_state(state['torch_rng'])
    torch.testing.assert_close(first, torch.rand(3))
    assert not (tmp_path / 'checkpoint.pt.tmp').exists()


def test_a_checkpoint_with_a_pickled_object_is_refused_and_runs_no_code(tmp_path):
    Planted.marker = tmp_path / 'ran'
    path = tmp_path / 'sent_to_me.pt'
    torch.save({'step': 1, 'model': {}, 'optimizer': Planted()}, path)
    with pytest.raises(CheckpointError, match='sent_to_me.pt: not a loadable checkpoint'):
        load_checkpoint(path)
    # The training entry point refuses it before it reads any data or writes anything.
    with pytest.raises(CheckpointError, match='only plain tensors'):
        train_featnet(FeatNetTrainConfig(data_root=str(tmp_path / 'nothing')), resume=str(path))
    assert not Planted.marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['sent_to_me.pt']


def test_truncated_missing_and_non_dict_checkpoints_are_refused(tmp_path):
    save_checkpoint(featnet_state(), tmp_path / 'good.pt')
    data = (tmp_path / 'good.pt').read_bytes()
    (tmp_path / 'cut.pt').write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match='cut.pt: not a loadable checkpoint'):
        load_checkpoint(tmp_path / 'cut.pt')
    with pytest.raises(CheckpointError, match='gone.pt: checkpoint not found'):
        load_checkpoint(tmp_path / 'gone.pt')
    torch.save([1, 2], tmp_path / 'list.pt')
    with pytest.raises(CheckpointError, match='is a dict, this holds list'):
        load_checkpoint(tmp_path / 'list.pt')
