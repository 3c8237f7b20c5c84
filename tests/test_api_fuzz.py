"""Property-based fuzzing of the HTTP API from its own OpenAPI schema: no server errors.

The schemathesis CLI generates valid and invalid requests for every operation,
with the write token, against a running daemon on the simulated stage (a real
control process and a real uvicorn), and fails on any 5xx. Its hooks
(fuzz_hooks.py) also put NaN, ±Infinity, 1e309, long strings and NUL bytes
in every body and path.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from stage_support import live_demo, simulated_runtime
from stagectl.config import parse_config
from stagectl.web.server import WebServer

TOKEN = "fuzz-token-0123456789abcdef"


def test_no_server_errors_anywhere_in_the_api(tmp_path: Path) -> None:
    data = live_demo(tmp_path / "runs", 3.0, autostart=True)
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    assert exe is not None, "schemathesis is installed by the test command"
    with simulated_runtime(parse_config(data)) as rt:
        web = WebServer(rt.bridge, rt.runs_dir, "127.0.0.1", 0, TOKEN)
        web.start()
        try:
            proc = subprocess.run(
                [
                    exe,
                    "run",
                    f"http://127.0.0.1:{web.port}/openapi.json",
                    "--checks",
                    "not_a_server_error",
                    "--header",
                    f"Authorization: Bearer {TOKEN}",
                    "--max-examples",
                    "30",
                    "--request-timeout",
                    "10",
                    # Health checks judge hypothesis's generators, not the API: a
                    # header that is an enum or absent makes "filter_too_much" fire
                    # on some seeds (a CI run failed on it with 737 of 737 requests
                    # passing). A real failure still prints its seed for a rerun.
                    "--suppress-health-check",
                    "filter_too_much,too_slow",
                ],
                capture_output=True,
                text=True,
                cwd=tmp_path,  # schemathesis keeps a cache in its working folder
                env={
                    **os.environ,
                    "SCHEMATHESIS_HOOKS": "fuzz_hooks",
                    "PYTHONPATH": str(Path(__file__).resolve().parent),
                },
                timeout=600,
                check=False,
            )
        finally:
            web.stop()
        assert rt.alive  # the daemon survived all of it
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    counts = re.search(r"(\d+) generated, (\d+) passed", out)
    assert counts is not None, out[-2000:]
    assert int(counts.group(1)) >= 100 and counts.group(1) == counts.group(2)
    assert re.search(r"Tested: 1[0-9]", out)  # every operation of the schema
