"""Batch-normalised LSTM (Cooijmans et al.; DESIGN §4), one recurrent state per track.

    gates = BN_x,t(W_x x) + BN_h,t(W_h h) (+ the BN shifts act as the gate bias)
    c'    = sigmoid(f) * c + sigmoid(i) * tanh(g)
    h'    = sigmoid(o) * tanh(BN_c,t(c'))

Every BN has its own statistics and affine parameters per time step t (t counted from the
track's first frame); steps at or past ``max_steps`` use the last step's BN. In training mode a
step's batch statistics are used (and its running statistics updated) when it has at least two
samples; otherwise, and always in eval mode, the running statistics of that step are used.
Samples of one batch may be at different steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from common.errors import ConfigError


class StepBatchNorm(nn.Module):
    """BatchNorm1d with one set of statistics and affine parameters per time step."""

    def __init__(self, num_features: int, max_steps: int, gamma: float = 1.0, momentum: float = 0.1, eps: float = 1e-5):
        super().__init__()
        if max_steps < 1:
            raise ConfigError(f"expected max_steps >= 1, got {max_steps}")
        self.max_steps, self.momentum, self.eps = max_steps, momentum, eps
        self.weight = nn.Parameter(torch.full((max_steps, num_features), float(gamma)))
        self.bias = nn.Parameter(torch.zeros(max_steps, num_features))
        self.register_buffer("running_mean", torch.zeros(max_steps, num_features))
        self.register_buffer("running_var", torch.ones(max_steps, num_features))

    def forward(self, x: Tensor, step: Tensor) -> Tensor:
        """x (N, F), step (N,) int64 (clamped to max_steps - 1)."""
        step = step.clamp(0, self.max_steps - 1)
        mean = self.running_mean[step]
        var = self.running_var[step]
        if self.training:
            mean, var = mean.clone(), var.clone()
            for s in torch.unique(step).tolist():
                rows = step == s
                if int(rows.sum()) < 2:
                    continue
                xs = x[rows]
                m, v = xs.mean(0), xs.var(0, unbiased=False)
                mean[rows], var[rows] = m, v
                with torch.no_grad():
                    n = xs.shape[0]
                    self.running_mean[s].lerp_(m.detach(), self.momentum)
                    self.running_var[s].lerp_(v.detach() * n / (n - 1), self.momentum)
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight[step] + self.bias[step]


class BNLSTMCell(nn.Module):
    def __init__(self, input_size: int, hidden_size: int, max_steps: int):
        super().__init__()
        self.input_size, self.hidden_size, self.max_steps = input_size, hidden_size, max_steps
        self.w_x = nn.Linear(input_size, 4 * hidden_size, bias=False)
        self.w_h = nn.Linear(hidden_size, 4 * hidden_size, bias=False)
        self.bn_x = StepBatchNorm(4 * hidden_size, max_steps, gamma=0.1)
        self.bn_h = StepBatchNorm(4 * hidden_size, max_steps, gamma=0.1)
        self.bn_c = StepBatchNorm(hidden_size, max_steps, gamma=0.1)
        nn.init.orthogonal_(self.w_h.weight)
        with torch.no_grad():  # forget-gate bias 1 (gate order i, f, g, o)
            self.bn_x.bias[:, hidden_size : 2 * hidden_size] = 1.0

    def forward(self, x: Tensor, h: Tensor, c: Tensor, step: Tensor) -> tuple[Tensor, Tensor]:
        """One step: x (N, input), h and c (N, hidden), step (N,) int64 -> (h', c')."""
        gates = self.bn_x(self.w_x(x), step) + self.bn_h(self.w_h(h), step)
        i, f, g, o = gates.chunk(4, dim=1)
        c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h_new = torch.sigmoid(o) * torch.tanh(self.bn_c(c_new, step))
        return h_new, c_new


@dataclass
class TrackStates:
    """Recurrent state per track key (any hashable): key -> (h (hidden,), c (hidden,), step). Not thread-safe."""

    hidden_size: int
    states: dict[object, tuple[Tensor, Tensor, int]] = field(default_factory=dict)

    def gather(self, keys, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """h, c (N, hidden) and step (N,) for keys; zeros and step 0 for keys not seen before."""
        zero = like.new_zeros(self.hidden_size)
        rows = [self.states.get(k, (zero, zero, 0)) for k in keys]
        if not rows:
            empty = like.new_zeros((0, self.hidden_size))
            return empty, empty, torch.zeros(0, dtype=torch.long, device=like.device)
        h = torch.stack([r[0] for r in rows])
        c = torch.stack([r[1] for r in rows])
        step = torch.tensor([r[2] for r in rows], dtype=torch.long, device=like.device)
        return h, c, step

    def scatter(self, keys, h: Tensor, c: Tensor, step: Tensor) -> None:
        """Store the new state of each key, at step + 1."""
        for k, hk, ck, sk in zip(keys, h, c, step.tolist()):
            self.states[k] = (hk, ck, sk + 1)

    def drop(self, keys) -> None:
        for k in keys:
            self.states.pop(k, None)

    def clear(self) -> None:
        self.states.clear()

    def __len__(self) -> int:
        return len(self.states)
