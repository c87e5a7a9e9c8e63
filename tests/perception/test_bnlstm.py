import pytest
import torch

from common.errors import ConfigError
from drone_agent.perception.bnlstm import BNLSTMCell, StepBatchNorm, TrackStates

torch.set_num_threads(1)


def steps(*values):
    return torch.tensor(values, dtype=torch.long)


def test_cell_shapes_and_empty_batch():
    torch.manual_seed(0)
    cell = BNLSTMCell(5, 7, max_steps=3)
    h, c = cell(torch.randn(4, 5), torch.zeros(4, 7), torch.zeros(4, 7), steps(0, 0, 0, 0))
    assert h.shape == c.shape == (4, 7)
    assert h.abs().max() < 1.0
    cell.eval()
    h0, c0 = cell(torch.zeros(0, 5), torch.zeros(0, 7), torch.zeros(0, 7), steps())
    assert h0.shape == c0.shape == (0, 7)


def test_per_step_statistics_are_separate():
    bn = StepBatchNorm(3, max_steps=4, momentum=1.0)
    x0 = torch.randn(64, 3)
    x2 = torch.randn(64, 3) * 3.0 + 10.0
    x = torch.cat([x0, x2])
    y = bn(x, torch.cat([torch.zeros(64, dtype=torch.long), torch.full((64,), 2)]))
    # each step group is normalised by its own batch statistics
    assert y[:64].mean(0).abs().max() < 1e-5 and y[64:].mean(0).abs().max() < 1e-5
    assert torch.allclose(y[64:].std(0, unbiased=False), torch.ones(3), atol=1e-3)
    assert torch.allclose(bn.running_mean[2], x2.mean(0), atol=1e-5)
    assert torch.allclose(bn.running_mean[0], x0.mean(0), atol=1e-5)
    assert bn.running_mean[1].eq(0).all() and bn.running_mean[3].eq(0).all()  # unused steps untouched


@pytest.mark.parametrize("step, used", [(0, 0), (2, 2), (3, 3), (4, 3), (50, 3)])
def test_clamped_past_max_steps(step, used):
    bn = StepBatchNorm(2, max_steps=4, momentum=1.0)
    x = torch.randn(8, 2) + 5.0
    bn(x, torch.full((8,), step))
    assert torch.allclose(bn.running_mean[used], x.mean(0), atol=1e-5)
    others = [s for s in range(4) if s != used]
    assert bn.running_mean[others].eq(0).all()


def test_eval_uses_running_stats_per_step_and_single_samples_in_training():
    bn = StepBatchNorm(2, max_steps=3)
    with torch.no_grad():
        bn.running_mean.copy_(torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))
        bn.running_var.copy_(torch.tensor([[1.0, 1.0], [4.0, 4.0], [9.0, 9.0]]))
    x = torch.full((3, 2), 5.0)
    want = torch.tensor([[5.0, 5.0], [2.0, 2.0], [1.0, 1.0]])
    bn.eval()
    assert torch.allclose(bn(x, steps(0, 1, 7)), want, atol=1e-4)
    bn.train()  # every step group has one sample: running statistics, not updated
    assert torch.allclose(bn(x, steps(0, 1, 2)), want, atol=1e-4)
    assert bn.running_mean[1].eq(1.0).all()


def test_eval_rows_are_independent_of_the_batch():
    torch.manual_seed(1)
    cell = BNLSTMCell(4, 6, max_steps=5)
    for _ in range(3):  # give the running statistics something to hold
        cell(torch.randn(16, 4), torch.randn(16, 6), torch.randn(16, 6), torch.full((16,), 1))
    cell.eval()
    x, h, c, st = torch.randn(3, 4), torch.randn(3, 6), torch.randn(3, 6), steps(0, 1, 9)
    hb, cb = cell(x, h, c, st)
    for i in range(3):
        hi, ci = cell(x[i : i + 1], h[i : i + 1], c[i : i + 1], st[i : i + 1])
        assert torch.allclose(hi, hb[i : i + 1], atol=1e-6) and torch.allclose(ci, cb[i : i + 1], atol=1e-6)


def test_gradient_through_time():
    torch.manual_seed(2)
    cell = BNLSTMCell(3, 4, max_steps=4)
    x0 = torch.randn(5, 3, requires_grad=True)
    h, c = torch.zeros(5, 4), torch.zeros(5, 4)
    for t in range(4):
        h, c = cell(x0 if t == 0 else torch.randn(5, 3), h, c, torch.full((5,), t))
    h.sum().backward()
    assert x0.grad.abs().sum() > 0


def test_track_states_carry_and_drop():
    states = TrackStates(hidden_size=2)
    like = torch.zeros(1)
    h, c, st = states.gather([3, 5], like)
    assert h.eq(0).all() and c.eq(0).all() and st.tolist() == [0, 0]
    states.scatter([3, 5], torch.ones(2, 2), torch.full((2, 2), 2.0), st)
    h, c, st = states.gather([5, 9], like)
    assert h[0].eq(1).all() and c[0].eq(2).all() and h[1].eq(0).all() and st.tolist() == [1, 0]
    states.drop([5, 42])
    assert len(states) == 1 and states.gather([5], like)[2].tolist() == [0]
    h, c, st = states.gather([], like)
    assert h.shape == (0, 2) and st.shape == (0,)
    states.clear()
    assert len(states) == 0


def test_bad_max_steps():
    with pytest.raises(ConfigError):
        StepBatchNorm(3, max_steps=0)
