"""Warnings repeated at the message rate reach the log at most once per period per kind."""

import logging
import time

from mavlink_io.ratelimit import RateLimitedLog


def test_a_flood_of_one_warning_is_logged_once_per_period(caplog):
    log = logging.getLogger("test.ratelimit")
    rl = RateLimitedLog(log, period_s=0.2)
    with caplog.at_level(logging.WARNING, logger="test.ratelimit"):
        for i in range(1000):
            rl.warning("absurd", "refused sample %d", i)
        rl.warning("leap", "another kind")
        time.sleep(0.25)
        rl.warning("absurd", "refused sample %d", 1000)
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["refused sample 0", "another kind",
                    "refused sample 1000 (999 more like it in the last 0.2 s)"]
