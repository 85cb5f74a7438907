"""A planner still loading in the background: on the wall clock the companion streams on
and asks for OFFBOARD only once everything is loaded (companion.runner.Runner.
_planner_ready); in lockstep it flies on, and a solve waits for what it needs."""

import re
import time
from pathlib import Path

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


class NeverDone(SqpRtiHpipm):
    """The default back-end whose larger slot variants are still loading for a minute."""

    def complete(self) -> None:
        if not getattr(self, "_slept", False):
            self._slept = True
            time.sleep(60.0)
        super().complete()


def _commands(summary: dict) -> list[tuple[str, ...]]:
    rows = Path(summary["log"]).read_text().splitlines()
    head = rows[0].split(",")
    keep = [i for i, name in enumerate(head) if name.startswith(("cmd_", "u_", "pos_"))]
    return [tuple(r.split(",")[i] for i in keep) for r in rows[1:]]


def test_lockstep_flies_on_while_the_planner_loads_and_flies_the_same(tmp_path,
                                                                      shared_planner):
    """In lockstep OFFBOARD does not wait for the background loading (a solve that needs
    a part waits for it instead), and the flight is the one a loaded planner flies."""
    pcfg = planner_config(CompanionConfig())
    loading = Planner(pcfg, backends=[NeverDone(pcfg, Problem(pcfg))])
    scenario = load_scenario("projectile")
    a = fly(scenario, CompanionConfig(), out_dir=tmp_path / "loading", planner=loading)
    assert not loading.ready  # flown and landed while the variants were still loading
    assert a["sim"]["offboard_engaged"] and a["end"] != "failsafe"
    b = fly(scenario, CompanionConfig(), out_dir=tmp_path / "loaded", planner=shared_planner)
    assert _commands(a) == _commands(b) and len(_commands(a)) > 50
