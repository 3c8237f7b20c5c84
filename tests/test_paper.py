"""The paper's results, reproduced on the simulated stage."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from conftest import config, config_dict, short
from stagectl.config import parse_config
from stagectl.core.impedance import steady_state_force_error_n
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate


@cache
def signals(name: str, **edits: tuple[tuple[str, object], ...]) -> np.ndarray:
    sections = {k: dict(v) for k, v in edits.items()}
    result = simulate(config(name, **sections), None, keep=True)
    assert result.signals is not None
    return result.signals


def per_stage_ss_error(s: np.ndarray) -> list[float]:
    out = []
    stage = s[:, COLUMN["stage_index"]]
    for k in range(int(stage.max()) + 1):
        idx = np.nonzero(stage == k)[0]
        tail = idx[int(len(idx) * 0.8) :]
        out.append(
            float(np.mean(np.abs(s[tail, COLUMN["force_desired_n"]] - s[tail, COLUMN["force_n"]])))
        )
    return out


def test_fixed_reference_on_an_ideal_servo_matches_eq5_within_1_percent() -> None:
    s = signals("paper-fig4", servo=(("ideal", True),))
    cfg = config_dict("paper-fig4")
    env = cfg["environment"]
    stiffness = [env["stiffness_n_per_mm"]] + [step["stiffness_n_per_mm"] for step in env["steps"]]
    measured = per_stage_ss_error(s)
    for ke, got in zip(stiffness, measured, strict=True):
        want = steady_state_force_error_n(
            cfg["impedance"]["stiffness_n_per_mm"],
            ke,
            20.0,
            cfg["generator"]["fixed"]["reference_mm"],
            env["location_mm"],
        )
        assert got == pytest.approx(want, rel=0.01), (ke, got, want)


def test_fig4_shows_the_large_steady_state_error() -> None:
    assert min(per_stage_ss_error(signals("paper-fig4"))) > 5.0


def test_fig6_reaches_below_0_01_n_in_every_stage_and_fig5_does_not() -> None:
    e6 = per_stage_ss_error(signals("paper-fig6"))
    e5 = per_stage_ss_error(signals("paper-fig5"))
    assert len(e6) == 3 and max(e6) < 0.01, e6
    assert min(e5) > 10 * max(e6), (e5, e6)  # the residual that position tracking error leaves


def test_fig6_learns_the_position_tracking_error() -> None:
    """u_f ends equal to x_c − x − e: the ILC supplies exactly the servo's shortfall."""
    s = signals("paper-fig6")
    last = s[-1]
    shortfall = last[COLUMN["position_command_mm"]] - last[COLUMN["position_mm"]]
    assert last[COLUMN["ilc_correction_mm"]] == pytest.approx(shortfall, rel=0.02)
    assert last[COLUMN["position_mm"]] == pytest.approx(
        last[COLUMN["position_reference_mm"]], abs=2e-6
    )


def test_fig8_stages_behave_as_in_the_experiment() -> None:
    s = signals("paper-fig8")
    e = per_stage_ss_error(s)
    assert e[1] < e[0]
    stage = s[:, COLUMN["stage_index"]]
    mean = [float(np.mean(s[stage == k, COLUMN["force_n"]])) for k in range(4)]
    assert abs(mean[2] - 20.0) < abs(mean[3] - 20.0), mean
    assert 0.5 < e[0] < 2.0  # the paper's stage 1: up to 0.95 N


def test_stage_switches_are_bumpless() -> None:
    """No step in x_c at a switch: the motion there is no larger than just before or after.

    A change of f_d moves x_c at the ramp rate (here 200 N/s over k̂_e ≈ 1000 N/mm,
    0.2 µm per tick) and that motion starts smoothly; a generator switch or the
    ILC fading out adds nothing visible.
    """
    data = short(config_dict("paper-fig8"), 6.0)
    data["stages"][2]["force_desired_n"] = 30.0  # and a change of f_d
    s = simulate(parse_config(data), None, keep=True).signals
    assert s is not None
    switches = np.nonzero(np.diff(s[:, COLUMN["stage_index"]]))[0] + 1
    assert len(switches) == 3
    step = np.abs(np.diff(s[:, COLUMN["position_command_mm"]]))
    for t in switches:
        at = step[t - 5 : t + 5].max()
        around = max(step[t - 200 : t - 5].max(), step[t + 5 : t + 200].max())
        assert at <= 1.2 * around, (t, at, around)
        assert at < 5e-4
    fd = s[:, COLUMN["force_desired_n"]]
    assert np.max(np.abs(np.diff(fd))) <= 200.0 / 1000 + 1e-12
