"""The weight average: its update rule, its warm-up, and its integer buffers."""

import pytest
import torch

from poselectr.ema import WeightAverage


def _model() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))


def test_average_follows_the_ema_rule_with_its_warm_up():
    model = _model()
    avg = WeightAverage(model, decay=0.9)
    w0 = model[0].weight.detach().clone()
    expected = w0.clone()
    for n in range(300):
        with torch.no_grad():
            model[0].weight.add_(1.0)
        d = min(0.9, (1 + n) / (10 + n))
        assert avg.current_decay() == pytest.approx(d)
        avg.update(model)
        expected = d * expected + (1 - d) * model[0].weight.detach()
        torch.testing.assert_close(avg.module[0].weight, expected)
    # late in the run the average lags the weights by about decay / (1 - decay) steps of +1
    lag = (model[0].weight - avg.module[0].weight).mean().item()
    assert 8.5 < lag < 9.01
    assert not any(p.requires_grad for p in avg.module.parameters()) and not avg.module.training


def test_batchnorm_statistics_are_averaged_and_step_counters_copied():
    model = _model()
    avg = WeightAverage(model, decay=0.5)
    model.train()
    for _ in range(4):
        model(torch.randn(8, 3) + 5.0)
        avg.update(model)
    bn, bn_avg = model[1], avg.module[1]
    assert bn_avg.num_batches_tracked.item() == bn.num_batches_tracked.item() == 4
    assert not torch.equal(bn_avg.running_mean, bn.running_mean)
    assert bn_avg.running_mean.abs().sum() > 0  # moved from its initial zeros


def test_state_round_trip_and_bad_decay():
    model = _model()
    avg = WeightAverage(model, decay=0.99)
    for _ in range(3):
        with torch.no_grad():
            model[0].bias.add_(0.5)
        avg.update(model)
    again = WeightAverage(_model(), decay=0.99)
    again.load_state_dict(avg.state_dict())
    assert again.updates == 3 and torch.equal(again.module[0].bias, avg.module[0].bias)
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="EMA decay"):
            WeightAverage(model, bad)
