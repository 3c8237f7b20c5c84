"""What the README promises about faults and reports matches the code."""

from __future__ import annotations

import json
import re
from pathlib import Path

from conftest import ROOT, run_cli
from stagectl.core.fault_help import FAULT_HELP
from stagectl.daemon.events import Fault

README = (ROOT / "README.md").read_text()


def test_every_fault_has_one_explanation_and_the_readme_lists_it() -> None:
    names = {f.label for f in Fault if f is not Fault.NONE}
    assert names == set(FAULT_HELP)  # no fault without its meaning, no stale entry
    for name, help_ in FAULT_HELP.items():
        row = next((line for line in README.splitlines() if line.startswith(f"| `{name}` |")), "")
        assert help_.meaning in row and help_.action in row, name


def test_the_report_keys_the_readme_names_are_the_reports(tmp_path: Path) -> None:
    run = tmp_path / "run.mcap"
    assert (
        run_cli(
            "sim", str(ROOT / "configs" / "paper-fig4.toml"), "--out", str(run), "--quiet"
        ).returncode
        == 0
    )
    report = json.loads(run_cli("report", str(run), "--json").stdout)
    section = README[README.index("## Reports") : README.index("## Recordings")]
    named = set(re.findall(r"`([a-z_]+)`", section))
    top = {"end_state", "fault", "fault_explained", "reached_contact", "events"}
    top |= {"contact_time_s", "contact_peak_n", "contact_peak_ratio", "stages"}
    top |= {"complete", "problem", "missing", "ticks"}
    per_stage = {"name", "index", "generator", "ilc", "t_start_s", "t_end_s", "mean_force_n"}
    per_stage |= {"ss_error_n", "rms_error_n", "max_force_n", "overshoot_pct", "settling_time_s"}
    assert top | per_stage <= named  # the README names each key
    assert top <= set(report) and per_stage <= set(report["stages"][0])  # and each exists
    assert report["end_state"] == "DONE" and report["fault"] is None


def test_the_docs_the_readme_links_exist() -> None:
    for link in re.findall(r"\]\((docs/[a-z]+\.md)\)", README):
        assert (ROOT / link).is_file(), link
