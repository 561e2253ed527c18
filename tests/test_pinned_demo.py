"""`make demo`'s pinned results.json (see test_pinned_behaviour.py)."""

import json

import pytest

from test_pinned_behaviour import PINNED, _assert_close, _demo_results


@pytest.mark.slow
def test_demo_reports_the_pinned_results(tmp_path):
    pinned = json.loads((PINNED / "demo_results.json").read_text())
    _assert_close(pinned, _demo_results(tmp_path))
