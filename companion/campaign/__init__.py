"""Campaigns: many randomized lockstep flights of a spec, per variant, with statistics.

``companion campaign SPEC.toml`` on the command line; in Python::

    from companion.campaign import load_spec, run_campaign, replay
    spec, text = load_spec("paper")
    result = run_campaign(spec, text, "runs/paper", variants=("nmpc",))

The cluster engine (Dask distributed) is imported only by ``companion.campaign.cluster``.
"""

from companion.campaign.dist import SpecError
from companion.campaign.spec import CampaignSpec
from companion.campaign.spec import load as load_spec

__all__ = ["CampaignSpec", "SpecError", "load_spec", "replay", "run_campaign"]


def __getattr__(name: str):  # heavy parts (pyarrow, the planner) load on first use
    if name in ("run_campaign", "replay"):
        from companion.campaign import execute

        return getattr(execute, name)
    raise AttributeError(name)
