"""A planner still loading in the background: the companion streams on and asks for
OFFBOARD only once everything is loaded (companion.runner.Runner._planner_ready)."""

import re
import time

from companion.config import CompanionConfig
from companion.controller import planner_config
from companion.demo import fly, load_scenario
from planner import Planner
from planner.backends.rti import SqpRtiHpipm
from planner.problem import Problem

LOAD_S = 3.0


class SlowToComplete(SqpRtiHpipm):
    """The default back-end whose background loading takes LOAD_S longer."""

    def complete(self) -> None:
        if not getattr(self, "_slept", False):
            self._slept = True
            time.sleep(LOAD_S)
        super().complete()


def test_offboard_waits_for_the_planner_on_the_wall_clock(tmp_path, caplog):
    pcfg = planner_config(CompanionConfig())
    planner = Planner(pcfg, backends=[SlowToComplete(pcfg, Problem(pcfg))])
    assert not planner.ready
    caplog.set_level("INFO", logger="companion.runner")
    s = fly(load_scenario("hover"), CompanionConfig(), out_dir=tmp_path, realtime=True,
            planner=planner)
    assert planner.ready
    assert any("OFFBOARD waits for it" in r.getMessage() for r in caplog.records)
    engaged = [e for e in s["sim"]["events"] if "-> OFFBOARD" in e]
    assert engaged, s["sim"]["events"]
    # simulator seconds from its start, which came within a second of the planner's build
    # (the stream alone would have engaged at about 1.25 s)
    assert float(re.match(r"\s*([\d.]+)", engaged[0]).group(1)) >= LOAD_S - 1.0
    assert s["sim"]["offboard_engaged"] and s["end"] != "failsafe"
