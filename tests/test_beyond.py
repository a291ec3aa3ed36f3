"""The two studies beyond the paper (scripts/reproduce/beyond_*.py): their cheap parts.

The runs themselves are measured by the scripts (docs/reproduction.md); here we check the
exponent fit and the sweep specification they build, which need no compilation.
"""

import importlib
import math
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts" / "reproduce"
sys.path.insert(0, str(SCRIPTS))


def test_exponent_fit_recovers_a_power_law():
    bic = importlib.import_module("beyond_initial_crack")
    H = np.array([7.0, 10.4, 13.9, 17.3])
    rng = np.random.default_rng(0)
    p = 2.3 * H ** (-2.0 / 3.0) * np.exp(rng.normal(0, 1e-3, H.size))
    slope, err = bic.fit_exponent([dict(H=h, p_star=q) for h, q in zip(H, p, strict=True)])
    assert slope == pytest.approx(-2.0 / 3.0, abs=5e-3)
    assert 0 < err < 0.01
    slope2, err2 = bic.fit_exponent([dict(H=7.0, p_star=1.0), dict(H=14.0, p_star=0.5)])
    assert slope2 == pytest.approx(-1.0) and math.isnan(err2)


def test_bracket_is_fixed_not_scaled_with_the_prediction():
    # A bracket placed around the prediction would hand its H-dependence to the measurement.
    bic = importlib.import_module("beyond_initial_crack")
    assert bic.P_BRACKET == (0.25, 2.5)
    assert set(bic.SCALES) == {"smoke", "small", "paper"}


@pytest.mark.parametrize("scale", ["smoke", "small", "paper"])
def test_hertz_sweep_spec_is_valid_and_covers_both_exponents(scale):
    bh = importlib.import_module("beyond_hertz")
    spec = bh.build_spec(bh.SCALES[scale])
    nus = {p.params["nu"] for p in spec.points}
    assert nus == {2.0, 1.5}
    assert len({p.hash for p in spec.points}) == len(spec.points)
    cfg = bh.SCALES[scale]
    assert len(spec.points) == 2 * len(cfg["K"]) * len(cfg["GK"])
    for p in spec.points:
        assert p.params["nx"] == p.params["ny"] == cfg["size"]
        assert p.params["G"] / p.params["K"] == pytest.approx(
            min(cfg["GK"], key=lambda g: abs(g - p.params["G"] / p.params["K"]))
        )


def test_log_bisection_brackets_the_threshold_and_refuses_a_bad_bracket():
    bic = importlib.import_module("beyond_initial_crack")
    seen = []

    def above(p):
        seen.append(p)
        return p >= 0.7

    lo, hi = bic.log_bisect(above, 0.25, 2.5, 7, "test")
    assert lo < 0.7 <= hi and hi / lo == pytest.approx(10 ** (1 / 128))
    assert seen[:2] == [0.25, 2.5] and len(seen) == 9
    with pytest.raises(RuntimeError, match="bottom of the bracket"):
        bic.log_bisect(above, 0.8, 2.5, 3, "test")
    with pytest.raises(RuntimeError, match="top of the bracket"):
        bic.log_bisect(above, 0.25, 0.5, 3, "test")
