import pytest


@pytest.fixture(scope="session")
def shared_planner():
    """One planner for every loopback flight: building it is the slow part."""
    from companion.config import CompanionConfig
    from companion.controller import planner_config
    from planner import Planner

    return Planner(planner_config(CompanionConfig()))
