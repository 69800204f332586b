"""The fault matrix in-process, and the promises around it that need no daemon.

The whole matrix (every fault at every phase it can reach, ``bench/reliability.py``'s
``ROWS``) runs through the daemon's socket in ``test_faults_daemon.py``.  Here:

* every fault x phase pair is either a row of the matrix or one of the pairs that
  cannot occur (``fsitrack.sim.faults.UNREACHABLE``, each with its reason);
* the finishing rows in-process, through the daemon's ``Service`` without the socket
  (``run_row_inprocess``: the same ``FaultArming``): a device lost after the last sample
  degrades a complete run, never fails it;
* the samples of a run cut short by the DMD are an exact prefix of the next, healthy
  run's (the fast bench is deterministic: no sample altered, none shifted).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from fsitrack.sim import faults

_PATH = Path(__file__).resolve().parents[2] / "bench" / "reliability.py"
_spec = importlib.util.spec_from_file_location("_fsitrack_reliability", _PATH)
R = sys.modules.setdefault(_spec.name, importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(R)

FINISHING = [r for r in R.rows() if r.phase == "finishing"]


def test_every_fault_at_every_phase_is_a_row_or_cannot_occur():
    rows = {(r.fault, r.phase) for r in R.rows(full=True)}
    for name, fault in faults.FAULTS.items():
        for phase in faults.PHASES:
            if (name, phase) in faults.UNREACHABLE:
                assert (name, phase) not in rows and phase not in fault.phases
                with pytest.raises(ValueError, match="cannot occur"):
                    faults.check(name, phase)
            else:
                assert (name, phase) in rows, f"{name}@{phase} can occur but is not in the matrix"
                faults.check(name, phase)
    with pytest.raises(ValueError, match="unknown fault"):
        faults.check("dmd_on_fire", "before")


@pytest.mark.parametrize("row", FINISHING, ids=[r.id for r in FINISHING])
def test_finishing_row_in_process(row, tmp_path):
    out = R.run_row_inprocess(row, tmp_path)
    result = out["result"]
    assert out["injected"], "the fault was never injected: the row tests nothing"
    assert out["outcome"] == row.outcome, result
    assert out["samples_lost"] == 0
    assert out["samples"].size == R.FRAMES * 10  # every sample of the complete run
    if row.outcome == R.DEGRADED:
        assert result["degraded"].startswith(row.device) and "while finishing" in result["degraded"]
        warned = [e for e in out["events"] if e["kind"] == "warning" and e["fields"].get("degraded")]
        assert warned and all(e["fields"]["device"] == row.device for e in warned)
    assert out["next"]["status"] == "success" and not out["next"].get("degraded"), out["next"]


def test_samples_of_a_failed_run_are_a_prefix_of_a_clean_run(tmp_path):
    """The DMD pulled mid-acquisition: what was stored is exactly the start of what the next,
    healthy run of the same request on the same seeded bench records."""
    row = next(r for r in R.rows() if r.id == "dmd_unplug@acquiring")
    out = R.run_row_inprocess(row, tmp_path)
    assert out["result"]["status"] == "failed"
    part, full = out["samples"], out["next_samples"]
    assert 0 < part.size < full.size == R.FRAMES * 10
    np.testing.assert_array_equal(part, full[: part.size])
