"""What the README promises about faults and reports matches the code."""

from __future__ import annotations

import json
import re
import subprocess
import sys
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
    per_stage |= {"force_desired_n", "segments"}
    assert top | per_stage | {"settings_note"} <= named  # the README names each key
    assert top <= set(report) and per_stage <= set(report["stages"][0])  # and each exists
    assert report["end_state"] == "DONE" and report["fault"] is None


def test_the_docs_the_readme_links_exist() -> None:
    for link in re.findall(r"\]\((docs/[a-z]+\.md)\)", README):
        assert (ROOT / link).is_file(), link


def _layout_paths() -> set[str]:
    """The .py files the README's Layout section lists, as paths under src/stagectl."""
    section = README[README.index("## Layout") :]
    block = section[section.index("```\n") + 4 : section.index("\n```", section.index("```\n") + 4)]
    paths, stack = set(), []
    for line in block.splitlines():
        if not line.startswith("  ") or not line.strip():
            continue  # the top line and the folders beside src/stagectl
        depth = (len(line) - len(line.lstrip(" "))) // 2 - 1
        name = line.split()[0]
        stack[depth:] = [name]
        if name.endswith(".py"):
            paths.add("".join(stack))
    return paths


def test_the_readme_layout_lists_every_module_and_no_other() -> None:
    src = ROOT / "src" / "stagectl"
    actual = {
        str(p.relative_to(src))
        for p in src.rglob("*.py")
        if p.name != "__init__.py" and "assets" not in p.parts
    }
    listed = _layout_paths()
    assert sorted(actual - listed) == [] and sorted(listed - actual) == []


def test_every_test_the_docs_name_exists_with_the_cases_they_name() -> None:
    """A table row that names its test is a promise only while that test exists: each
    `test_…` a doc names is a test pytest collects (in the file it names, when it names
    one), and each case it names, `[case-…]`, begins one of that test's ids."""
    sources = {p.name: p.read_text() for p in (ROOT / "tests").glob("test_*.py")}
    named: list[tuple[str, str | None, str, str | None]] = []
    for doc in sorted((ROOT / "docs").glob("*.md")):
        full: list[tuple[str | None, str]] = []  # the doc's whole names so far
        for line in doc.read_text().splitlines():
            last: tuple[str | None, str] | None = None  # the row's last whole name: `[case-…]`
            for cell in re.findall(r"`([^`]*test_[^`]*|…[^`]*|\[[^`\]]*-…\])`", line):
                whole = re.fullmatch(
                    r"(?:tests/(test_\w+\.py)::)?(test_\w+)(?:\[([^\]…]*)…?\])?", cell
                )
                short_ = re.fullmatch(r"…(\w+)…?\[([^\]…]*)…?\]", cell)  # `…part…[case]`
                if whole is not None:
                    last = whole.group(1), whole.group(2)
                    full.append(last)
                    named.append((doc.name, *whole.groups()))
                elif short_ is not None:
                    part, case = short_.groups()
                    hit = next((n for n in reversed(full) if part in n[1]), None)
                    assert hit is not None, f"{doc.name}: {cell} follows no test it abbreviates"
                    last = hit
                    named.append((doc.name, *hit, case))
                elif cell.startswith("[") and last is not None:
                    named.append((doc.name, *last, cell.strip("[]").rstrip("…")))
    assert len(named) > 35  # the CAN table alone names more: the pattern still reads them
    files = sorted(
        {
            f
            for _, file, name, _ in named
            for f in sources
            if f == file or (file is None and re.search(rf"^def {name}\(", sources[f], re.M))
        }
    )
    out = subprocess.run(
        # -n0: the collection in this process, not in a worker per core (addopts' -n auto)
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-n0", "-p", "no:randomly"]
        + [f"tests/{f}" for f in files],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    ids = [line for line in out.splitlines() if "::" in line]
    for doc, file, name, case in named:
        prefix = f"tests/{file}::{name}" if file else None
        mine = [i for i in ids if (i.startswith(prefix) if prefix else f"::{name}" in i)]
        assert any(i.split("::")[-1].split("[")[0] == name for i in mine), (
            f"{doc}: {name} is no test"
        )
        if case:
            assert any(f"::{name}[{case}" in i for i in mine), (
                f"{doc}: {name}[{case}…]: no such case"
            )


def test_ci_runs_exactly_the_readmes_test_command() -> None:
    """The README's second command is what a fresh clone's CI runs, to the character: an
    install step the README lacks would fail there, not on a user's machine."""
    blocks = re.findall(r"```sh\n(.*?)\n```", README, flags=re.S)
    test_command = blocks[1].strip()
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert ci[-1].strip() == test_command
    assert "pytest" in test_command and "playwright" not in test_command  # no browser download
