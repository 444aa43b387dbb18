"""The one-process run shortens the interpreter's thread switch interval while the graph runs and puts the
previous one back afterwards, also when the run raises (issue 15: every node shares one GIL there)."""

from __future__ import annotations

import sys

import pytest


def test_the_switch_interval_is_set_for_the_run_and_restored_after_it():
    from fluo_mocap_bringup.ros.runner.inprocess import SWITCH_INTERVAL_S, switch_interval

    before = sys.getswitchinterval()
    assert SWITCH_INTERVAL_S < before  # shorter than CPython's 5 ms default
    with switch_interval(SWITCH_INTERVAL_S):
        assert sys.getswitchinterval() == pytest.approx(SWITCH_INTERVAL_S)
    assert sys.getswitchinterval() == before
    with pytest.raises(RuntimeError), switch_interval(SWITCH_INTERVAL_S):
        raise RuntimeError("a run that fails")
    assert sys.getswitchinterval() == before


def test_run_in_process_runs_the_graph_at_that_interval(monkeypatch):
    from fluo_mocap_bringup.ros.runner import inprocess

    seen = []
    monkeypatch.setattr(inprocess, "_run", lambda *args: seen.append(sys.getswitchinterval()) or {"ok": True})
    before = sys.getswitchinterval()
    assert inprocess.run_in_process(None, {}, []) == {"ok": True}
    assert seen == [pytest.approx(inprocess.SWITCH_INTERVAL_S)] and sys.getswitchinterval() == before
