"""The learners' optimizers (learning/optimizers.py) step bit-identically to torch.optim, share its checkpoint
format both ways, and keep torch._dynamo out of a training process (the memory they exist to save)."""
import copy
import subprocess
import sys
import textwrap

import pytest
import torch

from uav_ipp_train.learning import optimizers

CASES = {
    'adam': (lambda p: optimizers.Adam(p, lr=1e-2), lambda p: torch.optim.Adam(p, lr=1e-2)),
    'adam_gan_betas': (lambda p: optimizers.Adam(p, lr=1e-2, betas=(0.5, 0.999)),
                       lambda p: torch.optim.Adam(p, lr=1e-2, betas=(0.5, 0.999))),
    'rmsprop': (lambda p: optimizers.RMSprop(p, lr=1e-3), lambda p: torch.optim.RMSprop(p, lr=1e-3)),
    'rmsprop_momentum': (lambda p: optimizers.RMSprop(p, lr=1e-3, momentum=0.9),
                         lambda p: torch.optim.RMSprop(p, lr=1e-3, momentum=0.9)),
    'sgd': (lambda p: optimizers.SGD(p, lr=1e-2), lambda p: torch.optim.SGD(p, lr=1e-2)),
    'sgd_momentum': (lambda p: optimizers.SGD(p, lr=1e-2, momentum=0.9),
                     lambda p: torch.optim.SGD(p, lr=1e-2, momentum=0.9)),
}


def network():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.Tanh(), torch.nn.Linear(5, 3))


def train_steps(net, optimizer, generator, steps):
    for _ in range(steps):
        x = torch.randn(16, 7, generator=generator)
        optimizer.zero_grad()
        (net(x) - x[:, :3]).pow(2).mean().backward()
        optimizer.step()


def same_parameters(a, b):
    return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


@pytest.mark.parametrize('case', sorted(CASES))
def test_each_step_equals_torch_optim(case):
    ours, theirs = CASES[case]
    a, b = network(), network()
    oa, ob = ours(a.parameters()), theirs(b.parameters())
    ga, gb = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    for step in range(25):
        train_steps(a, oa, ga, 1)
        train_steps(b, ob, gb, 1)
        assert same_parameters(a, b), f'{case}: parameters differ after step {step + 1}'
    assert not same_parameters(a, network()), 'the optimizer did not move the parameters'


@pytest.mark.parametrize('case', sorted(CASES))
@pytest.mark.parametrize('direction', ['torch_to_ours', 'ours_to_torch'])
def test_state_dicts_resume_across_implementations(case, direction):
    """A checkpoint written by one implementation resumes in the other exactly as an uninterrupted run."""
    ours, theirs = CASES[case]
    first, second = (theirs, ours) if direction == 'torch_to_ours' else (ours, theirs)
    reference, net = network(), network()
    reference_optimizer = first(reference.parameters())
    train_steps(reference, reference_optimizer, torch.Generator().manual_seed(2), 20)

    generator = torch.Generator().manual_seed(2)
    optimizer = first(net.parameters())
    train_steps(net, optimizer, generator, 10)
    saved = copy.deepcopy(optimizer.state_dict())
    resumed = second(net.parameters())
    resumed.load_state_dict(saved)
    train_steps(net, resumed, generator, 10)
    assert same_parameters(net, reference)


def test_mismatched_state_is_a_clear_error():
    optimizer = optimizers.Adam(network().parameters())
    other = optimizers.Adam(torch.nn.Linear(2, 2).parameters())
    with pytest.raises(ValueError, match='parameters'):
        optimizer.load_state_dict(other.state_dict())
    amsgrad = torch.optim.Adam(network().parameters(), amsgrad=True)
    with pytest.raises(ValueError, match='amsgrad'):
        optimizer.load_state_dict(amsgrad.state_dict())
    with pytest.raises(ValueError, match='no parameters'):
        optimizers.SGD([], lr=0.1)


def test_a_training_cycle_does_not_import_torch_dynamo(tmp_path):
    """torch.optim imports torch._dynamo (+73 MiB resident); a training run, its checkpoint and resume stay
    without it. In a subprocess: this test process may have imported it already."""
    script = textwrap.dedent(f"""
        import sys
        from uav_ipp_train.learning.training import PRESETS, Trainer
        for learner in ('coma', 'mappo'):
            run = {str(tmp_path)!r} + '/' + learner
            config = PRESETS['smoke'].replace(cycles=1, eval_every=1, eval_missions=2, learner=learner)
            Trainer(config, run, tensorboard=False).train()
            Trainer.resume(run, tensorboard=False)
        print(sorted(m for m in sys.modules if m.startswith(('torch._dynamo', 'sympy'))))
    """)
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == '[]'
