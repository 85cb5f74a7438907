"""Solver back-ends behind one interface (planner.backends.base.Backend).

alpaqa_panoc (PANOC + ALM, the paper's solver) is registered only where the optional
alpaqa package imports; everything else works without it.
"""

from __future__ import annotations

import logging

import casadi as ca

from planner.backends.base import Backend, BackendResult
from planner.backends.nlp import FatropBackend, IpoptBackend
from planner.backends.rti import SqpRtiHpipm

logger = logging.getLogger(__name__)

DEFAULT_BACKEND = SqpRtiHpipm.name

BACKEND_CLASSES: dict[str, type[Backend]] = {
    SqpRtiHpipm.name: SqpRtiHpipm,
    FatropBackend.name: FatropBackend,
    IpoptBackend.name: IpoptBackend,
}

try:
    from planner.backends.alpaqa_panoc import AlpaqaPanoc
except ImportError as exc:  # optional extra, outside the default install
    logger.debug("alpaqa back-end unavailable: %s", exc)
else:
    BACKEND_CLASSES[AlpaqaPanoc.name] = AlpaqaPanoc


def available_backends() -> tuple[str, ...]:
    """Back-ends whose solver plugin is installed, default first."""
    have = {
        SqpRtiHpipm.name: ca.has_conic("hpipm"),
        FatropBackend.name: ca.has_nlpsol("fatrop"),
        IpoptBackend.name: ca.has_nlpsol("ipopt"),
    }
    return tuple(name for name in BACKEND_CLASSES if have.get(name, True))


__all__ = ["BACKEND_CLASSES", "DEFAULT_BACKEND", "Backend", "BackendResult",
           "available_backends"]
