"""The contact transition, and the paper's own behaviour kept."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import config_dict
from stagectl.config import parse_config
from stagectl.headless.kernel import COLUMN
from stagectl.headless.run import simulate


def _run(data: dict[str, object]) -> np.ndarray:
    s = simulate(parse_config(data), None, keep=True).signals
    assert s is not None
    return s


def _contact_peak(s: np.ndarray) -> float:
    """Largest force from first contact to the end of that stage."""
    contact = np.nonzero(s[:, COLUMN["in_contact"]] > 0.5)[0]
    assert contact.size, "the tool never touched"
    first = int(contact[0])
    stage = s[:, COLUMN["stage_index"]]
    end = np.nonzero(stage[first:] != stage[first])[0]
    stop = first + int(end[0]) if end.size else stage.size
    return float(s[first:stop, COLUMN["force_n"]].max())


def _ss_errors(s: np.ndarray) -> list[float]:
    stage = s[:, COLUMN["stage_index"]]
    out = []
    for k in np.unique(stage):
        idx = np.nonzero(stage == k)[0]
        tail = idx[int(idx.size * 0.8) :]
        out.append(float(np.mean(np.abs(20.0 - s[tail, COLUMN["force_n"]]))))
    return out


def test_paper_fig6_approach_peaks_below_1_10_fd_and_ilc_stages_reach_0_01_n() -> None:
    data = config_dict("paper-fig6")
    assert data["contact"]["strategy"] == "approach"  # what the shipped config runs
    s = _run(data)
    assert _contact_peak(s) <= 1.10 * 20.0
    errors = _ss_errors(s)
    assert len(errors) == 3 and max(errors) < 0.01, errors


def test_the_printed_behaviour_stays_reproducible_and_overshoots_near_2_fd() -> None:
    data = config_dict("paper-fig6")
    data["contact"]["strategy"] = "paper"
    peak = _contact_peak(_run(data))
    assert 1.8 * 20.0 < peak < 2.6 * 20.0, peak


@pytest.mark.parametrize("stiffness", [1500.0, 4000.0])
def test_approach_from_free_space_limits_speed_and_peak(stiffness: float) -> None:
    """0.1 mm of free space at 0.05 mm/s: contact after ≈ 2 s, peak ≤ 1.10·f_d."""
    data = config_dict("paper-fig6")
    data["run"]["start_position_mm"] = 0.0
    data["generator"]["fixed"]["reference_mm"] = 0.0
    data["contact"] = {"strategy": "approach", "approach_velocity_mm_per_s": 0.05}
    data["environment"] = {"stiffness_n_per_mm": stiffness, "location_mm": 0.1}
    data["stages"] = [dict(data["stages"][0], duration_s=6.0)]
    s = _run(data)
    contact = np.nonzero(s[:, COLUMN["in_contact"]] > 0.5)[0]
    assert 1.9 < s[contact[0], COLUMN["t_s"]] < 2.2
    before = s[: contact[0], COLUMN["position_mm"]]
    speed = np.abs(np.diff(before)).max() * data["run"]["rate_hz"]
    assert speed <= 0.05 * 1.05
    assert _contact_peak(s) <= 1.10 * 20.0
    assert abs(_ss_errors(s)[0]) < 0.05


def test_gated_leaves_the_ilc_silent_in_free_space_and_paper_does_not() -> None:
    out = {}
    for strategy in ("gated", "paper"):
        data = config_dict("paper-fig6")
        data["contact"]["strategy"] = strategy
        data["stages"] = [dict(data["stages"][0], duration_s=1.0)]
        s = _run(data)
        free = s[:, COLUMN["in_contact"]] < 0.5
        out[strategy] = float(np.abs(s[free, COLUMN["ilc_correction_mm"]]).max())
    assert out["gated"] == 0.0
    assert out["paper"] > 1e-4  # eq 15 integrates f_d once the ILC has faded in


def test_only_the_first_ramp_after_contact_is_slow() -> None:
    """f_d climbs at f_d/force_ramp_s after contact; a later change ramps at the usual rate."""
    data = config_dict("paper-fig6")
    data["environment"]["steps"] = []
    first = dict(data["stages"][0], duration_s=3.0)
    data["stages"] = [first, dict(first, name="more", force_desired_n=25.0)]
    s = _run(data)
    fd = s[:, COLUMN["force_desired_n"]]
    contact = int(np.nonzero(s[:, COLUMN["in_contact"]] > 0.5)[0][0])
    slope = (fd[contact + 500] - fd[contact + 100]) / 0.4  # N/s, inside the first ramp
    assert slope == pytest.approx(25.0 / 1.0, rel=0.01)  # the largest f_d / force_ramp_s
    switch = int(np.nonzero(np.diff(s[:, COLUMN["stage_index"]]))[0][0]) + 1
    assert fd[switch + 30] == pytest.approx(25.0)  # 5 N at run.force_ramp_n_per_s = 200 N/s
