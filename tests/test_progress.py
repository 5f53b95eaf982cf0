"""Progress lines of long calls (sfs_jax.progress): a solve or a compile that runs past the
interval is reported while it runs, a short one prints nothing, and the reporter stops with
the call, also when it raises."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from sfs_jax.config import config_from_dict
from sfs_jax.fitting import fit_scene
from sfs_jax.progress import with_progress
from sfs_jax.synthetic import make_scene


def _reporter_threads():
    return [t for t in threading.enumerate() if t.name == "sfs_jax-progress"]


def test_a_long_call_is_reported_while_it_runs_and_a_short_one_is_not():
    lines = []
    assert with_progress(lambda: time.sleep(0.35) or 7, "stage l2 running", interval=0.1, log=lines.append) == 7
    assert len(lines) >= 2
    assert all(line.startswith("  stage l2 running: ") and line.endswith(" s so far") for line in lines)
    quiet = []
    with_progress(lambda: None, "stage l2 running", interval=0.1, log=quiet.append)
    time.sleep(0.25)
    assert quiet == []  # the reporter ended with the call: nothing after it returned
    assert _reporter_threads() == []


def test_the_reporter_stops_when_the_call_raises():
    lines = []

    def fails():
        time.sleep(0.15)
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        with_progress(fails, "compiling stage robust", interval=0.05, log=lines.append)
    n = len(lines)
    time.sleep(0.2)
    assert n >= 1 and len(lines) == n
    assert _reporter_threads() == []


def test_a_fit_reports_its_stages_through_the_package_logger(caplog, monkeypatch):
    """With the interval at 0 s every compile and solve of a real fit logs a progress line on
    the ``sfs_jax`` logger (what ``sfs-jax`` prints; ``--quiet`` raises its level)."""
    import sfs_jax.progress as progress

    monkeypatch.setattr(progress, "PROGRESS_INTERVAL_S", 0.001)
    monkeypatch.setattr(progress.with_progress, "__defaults__", (0.001, None))
    sc = make_scene("sphere", size=16, num_lights=4)
    cfg = config_from_dict({"data": {"format": "synthetic", "size": 16}, "fit": {"max_steps": 5}})
    with caplog.at_level(logging.INFO, logger="sfs_jax"):
        fit_scene(sc, cfg, log=None)
    msgs = [r.getMessage() for r in caplog.records if r.name == "sfs_jax"]
    assert any(m.startswith("  stage l2 running (at most 5 LM steps): ") for m in msgs), msgs[:5]
    assert _reporter_threads() == []
