import numpy as np
import pytest
import torch

from dspv2.normalization import FeatureStats, NormalizationStats, Normalizer, compute_stats


def test_percentile_bounds_and_range_floor():
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(0, 100, 10000), np.full(10000, 0.3)], -1)
    s = compute_stats(x, range_floor=1e-3)
    assert s.low[0] == pytest.approx(5, abs=0.5) and s.high[0] == pytest.approx(95, abs=0.5)
    assert s.high[1] - s.low[1] == pytest.approx(1e-3) and (s.high[1] + s.low[1]) / 2 == pytest.approx(0.3)


@pytest.mark.parametrize("mode, lo, hi", [("min_max_01", 0.0, 1.0), ("min_max_11", -1.0, 1.0)])
def test_normalizer_roundtrip(mode, lo, hi):
    stats = FeatureStats(low=[1.0, -2.0], high=[3.0, 2.0])
    n = Normalizer(stats, mode)
    x = torch.tensor([[1.0, -2.0], [3.0, 2.0], [5.0, 0.0]])
    y = n.normalize(x)
    assert torch.allclose(y[0], torch.tensor([lo, lo])) and torch.allclose(y[1], torch.tensor([hi, hi]))
    assert y[2, 0] > hi, "values are not clipped, as the authors do"
    assert torch.allclose(n.unnormalize(y), x)
    with pytest.raises(ValueError, match="expected last dimension 2"):
        n.normalize(torch.zeros(3))


def test_stats_save_load_and_validation(tmp_path):
    stats = NormalizationStats({"action": compute_stats(np.random.default_rng(0).normal(size=(100, 4)))})
    stats.save(tmp_path / "n.json")
    assert NormalizationStats.load(tmp_path / "n.json") == stats
    with pytest.raises(ValueError, match="NaN"):
        FeatureStats(low=[float("nan")], high=[1.0])
    with pytest.raises(ValueError, match="non-finite values in rows \\[3\\]"):
        x = np.zeros((5, 2))
        x[3, 1] = np.nan
        compute_stats(x)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json"):
        NormalizationStats.load(tmp_path / "bad.json")
