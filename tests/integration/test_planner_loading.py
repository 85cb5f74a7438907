"""A planner still loading in the background: on the wall clock the companion streams on
and asks for OFFBOARD only once everything is loaded; in lockstep it does not wait, and
the flight is the one a loaded planner flies (companion.runner.Runner._planner_ready)."""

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
    """The default back-end whose background loading takes load_s longer."""

    load_s = LOAD_S

    def complete(self) -> None:
        if not getattr(self, "_slept", False):
            self._slept = True
            time.sleep(self.load_s)
        super().complete()


class VerySlowToComplete(SlowToComplete):
    load_s = 30.0  # longer than any lockstep flight here, however busy the machine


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


def test_lockstep_does_not_wait_for_loading_and_flies_as_a_loaded_planner(tmp_path):
    pcfg = planner_config(CompanionConfig())
    loaded = Planner(pcfg)
    assert loaded.wait_ready(120.0)
    ref = fly(load_scenario("multiple"), CompanionConfig(), out_dir=tmp_path / "loaded",
              planner=loaded)
    slow = Planner(pcfg, backends=[VerySlowToComplete(pcfg, Problem(pcfg))])
    s = fly(load_scenario("multiple"), CompanionConfig(), out_dir=tmp_path / "slow",
            planner=slow)
    assert not slow.ready  # flown while its larger variants were still loading
    assert s["sim"]["offboard_engaged"] and s["end"] != "failsafe"
    assert s["obstacles"] == ref["obstacles"]  # the same flight, bit for bit
    assert s["sim"]["final_pos_ned_m"] == ref["sim"]["final_pos_ned_m"]
