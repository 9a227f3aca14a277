"""The REST API against its own OpenAPI document: a bounded, seeded schemathesis run
(PyPI) against the real server, every check but one, with no failures.

The check left out, `positive_data_acceptance`, asks every schema-valid request to be
accepted; an `OpenSession` has constraints across fields that JSON Schema does not say
(a velocity source needs the vehicle's geometry, a bundle must exist under `models/`,
a snapshot must carry the server's MAC), so schema-valid requests are rightly refused.
Its converse, `negative_data_rejection` (every schema-invalid request refused), runs:
the document's bounds are the server's own (`tests/clients/test_openapi.py` and
`server::rest` tests keep them equal).

Needs the debug binary (`cargo build`, which `cargo test` in scripts/test has done)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


ST = Path(sys.executable).parent / "st"


def test_schemathesis_finds_nothing(server):
    http = "http://" + server["http"]
    out = subprocess.run(
        [str(ST), "run", f"{http}/openapi.json", "--checks", "all",
         "--exclude-checks", "positive_data_acceptance", "--max-examples", "50",
         "--seed", "20261223", "--workers", "1", "--no-color"],
        capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert " passed" in out.stdout and "failed" not in out.stdout.split("SUMMARY")[-1], out.stdout[-3000:]
