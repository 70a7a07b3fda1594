"""Campaign (issue #20): SIGKILL the gateway at random moments, 50 times (`make soak`).

Each kill: ≤ 1 flush interval lost, no duplicates, every segment sealed after the restart
(the checks of ``test_crash._crash_loop``). `make test` runs ``test_crash_loop_short``
(3 kills) instead of a copy of it here.
"""

from __future__ import annotations

import pytest

from tests.campaign_checks import print_figures
from tests.integration.test_crash import _crash_loop

pytestmark = pytest.mark.integration


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_gateway_kill_campaign(procs, tmp_path):
    figures = _crash_loop(procs, tmp_path, kills=50, seed=20)
    print_figures("gateway SIGKILL", figures)
    assert figures["kills"] >= 50 and figures["duplicates"] == 0
