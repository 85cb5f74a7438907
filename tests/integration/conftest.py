import pytest


@pytest.fixture(scope="session")
def shared_planner():
    """One planner for every loopback flight: building it is the slow part."""
    from companion.config import CompanionConfig
    from companion.controller import planner_config
    from planner import Planner

    planner = Planner(planner_config(CompanionConfig()))
    planner.wait_ready()  # flights on the wall clock start with nothing loading
    return planner
