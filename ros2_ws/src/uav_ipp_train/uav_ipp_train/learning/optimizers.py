"""Adam, RMSprop and SGD (with momentum) for the learners, without importing ``torch._dynamo``.

Why not ``torch.optim``: every ``torch.optim`` optimizer imports ``torch._dynamo`` on construction and on each
``step`` (``torch._disable_dynamo``), which pulls in sympy and ~800 modules: +73 MiB of resident memory in every
training process, for nothing on this CPU-only eager path (issue 15's 500 MiB target).

Each class performs, tensor by tensor, the arithmetic of torch's default CPU path (the single-tensor one, no
weight decay, no amsgrad / centering / nesterov), so a run gives bit-identical parameters to ``torch.optim``
(``test_optimizers.py`` checks every step against it). ``state_dict`` / ``load_state_dict`` use torch's
format, so checkpoints written with ``torch.optim`` optimizers resume here and the other way round.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable

import torch


class Optimizer(ABC):
    """The parts the learners use: ``zero_grad``, ``step``, ``state_dict`` / ``load_state_dict``."""

    STATE_KEYS: tuple[str, ...] = ()
    # torch.optim's options of this class at the values implemented here: written into state_dict so torch.optim
    # loads it, and checked on load so a state of another variant (weight decay, amsgrad, ...) is an error
    FIXED_OPTIONS: dict = {}

    def __init__(self, parameters: Iterable[torch.nn.Parameter], **hyper):
        self.params = list(parameters)
        if not self.params:
            raise ValueError(f'{type(self).__name__}: no parameters to optimize')
        self.hyper = hyper
        self.state: list[dict[str, torch.Tensor]] = [{} for _ in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for p, state in zip(self.params, self.state):
            if p.grad is not None:
                self._update(p, p.grad, state)

    @abstractmethod
    def _update(self, p: torch.Tensor, grad: torch.Tensor, state: dict) -> None:
        """One step of parameter ``p`` with gradient ``grad``; ``state`` is its (initially empty) state."""

    def state_dict(self) -> dict:
        return {'state': {i: dict(s) for i, s in enumerate(self.state) if s},
                'param_groups': [{**self.hyper, **self.FIXED_OPTIONS, 'params': list(range(len(self.params)))}]}

    def load_state_dict(self, state_dict: dict) -> None:
        groups = state_dict['param_groups']
        if len(groups) != 1 or len(groups[0]['params']) != len(self.params):
            raise ValueError(f'{type(self).__name__}: the state has {sum(len(g["params"]) for g in groups)} '
                             f'parameters in {len(groups)} groups, this optimizer 1 group of {len(self.params)}')
        other = {k: groups[0][k] for k, v in self.FIXED_OPTIONS.items() if groups[0].get(k, v) != v}
        if other:
            raise ValueError(f'{type(self).__name__}: the state is of a variant not implemented here: {other}')
        self.hyper = {k: groups[0][k] for k in self.hyper}    # as torch: the saved hyperparameters win
        saved = state_dict['state']
        self.state = []
        for i, p in zip(groups[0]['params'], self.params):
            s = saved.get(i, {})
            # as torch: the step count stays float32, buffers take the parameter's dtype and device
            self.state.append({k: (v.clone() if k == 'step' else v.to(p.dtype).clone())
                               for k, v in s.items() if k in self.STATE_KEYS and v is not None})


class Adam(Optimizer):
    STATE_KEYS = ('step', 'exp_avg', 'exp_avg_sq')
    FIXED_OPTIONS = dict(weight_decay=0, amsgrad=False, maximize=False, foreach=None, capturable=False,
                         differentiable=False, fused=None, decoupled_weight_decay=False)

    def __init__(self, parameters, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        super().__init__(parameters, lr=lr, betas=tuple(betas), eps=eps)

    def _update(self, p, grad, state):
        lr, (beta1, beta2), eps = self.hyper['lr'], self.hyper['betas'], self.hyper['eps']
        if not state:
            state.update(step=torch.tensor(0.0), exp_avg=torch.zeros_like(p), exp_avg_sq=torch.zeros_like(p))
        state['step'] += 1
        state['exp_avg'].lerp_(grad, 1 - beta1)
        state['exp_avg_sq'].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        step = state['step'].item()
        step_size = lr / (1 - beta1 ** step)
        denom = (state['exp_avg_sq'].sqrt() / (1 - beta2 ** step) ** 0.5).add_(eps)
        p.addcdiv_(state['exp_avg'], denom, value=-step_size)


class RMSprop(Optimizer):
    STATE_KEYS = ('step', 'square_avg', 'momentum_buffer')
    FIXED_OPTIONS = dict(weight_decay=0, centered=False, capturable=False, foreach=None, maximize=False,
                         differentiable=False)

    def __init__(self, parameters, lr: float = 1e-2, alpha: float = 0.99, eps: float = 1e-8, momentum: float = 0.0):
        super().__init__(parameters, lr=lr, alpha=alpha, eps=eps, momentum=momentum)

    def _update(self, p, grad, state):
        lr, alpha, eps, momentum = (self.hyper[k] for k in ('lr', 'alpha', 'eps', 'momentum'))
        if not state:
            state.update(step=torch.tensor(0.0), square_avg=torch.zeros_like(p))
            if momentum > 0:
                state['momentum_buffer'] = torch.zeros_like(p)
        state['step'] += 1
        state['square_avg'].mul_(alpha).addcmul_(grad, grad, value=1 - alpha)
        avg = state['square_avg'].sqrt().add_(eps)
        if momentum > 0:
            state['momentum_buffer'].mul_(momentum).addcdiv_(grad, avg)
            p.add_(state['momentum_buffer'], alpha=-lr)
        else:
            p.addcdiv_(grad, avg, value=-lr)


class SGD(Optimizer):
    STATE_KEYS = ('momentum_buffer',)
    FIXED_OPTIONS = dict(dampening=0, weight_decay=0, nesterov=False, maximize=False, foreach=None,
                         differentiable=False, fused=None)

    def __init__(self, parameters, lr: float, momentum: float = 0.0):
        super().__init__(parameters, lr=lr, momentum=momentum)

    def _update(self, p, grad, state):
        lr, momentum = self.hyper['lr'], self.hyper['momentum']
        if momentum != 0:
            if 'momentum_buffer' not in state:
                state['momentum_buffer'] = grad.detach().clone()
            else:
                state['momentum_buffer'].mul_(momentum).add_(grad)
            grad = state['momentum_buffer']
        p.add_(grad, alpha=-lr)
