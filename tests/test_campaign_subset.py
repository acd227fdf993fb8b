"""The fault campaign's short subset (``tools/fault-campaign --ci``): one simulated-arm daemon, a fault
injected at run time per scenario, each judged by its own criterion (tools/campaign/scenarios.py).
Each scenario runs once, as in ``.ci/run``'s whole campaign: no retries.

The whole campaign (with the 10 000-payload fuzz, the goal flood, CPU contention) is
``tools/fault-campaign``; it takes a few minutes.
"""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from campaign.scenarios import SCENARIOS, Campaign  # noqa: E402

CI = [(name, fn) for name, fn, ci in SCENARIOS if ci]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    c = Campaign(tmp_path_factory.mktemp("campaign"))
    yield c
    c.close()
    for rig in c.rigs:
        assert rig.daemon.returncode == 0, rig.daemon.output()[-2000:]


def test_the_subset_covers_the_fault_classes():
    names = {name for name, _ in CI}
    assert {"loss_1pct_tracking", "motor_silent_for_good", "bus_off_and_reset", "corrupt_and_out_of_range_replies",
            "unknown_can_ids", "invalid_goals_refused", "sigterm_mid_motion"} <= names
    assert len(SCENARIOS) >= 14


@pytest.mark.parametrize("name, scenario", CI, ids=[name for name, _ in CI])
def test_scenario_holds(campaign, name, scenario):
    held, detail = campaign.run(scenario)
    assert held, detail
