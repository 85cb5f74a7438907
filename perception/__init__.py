"""Obstacle tracks: Kalman filter, trajectory class selection and horizon prediction."""

from perception.config import TrackerConfig
from perception.records import (
    Measurement,
    MotionClass,
    ObstaclePrediction,
    TrackerStats,
    UpdateResult,
)
from perception.tracker import Tracker

__all__ = [
    "Measurement",
    "MotionClass",
    "ObstaclePrediction",
    "Tracker",
    "TrackerConfig",
    "TrackerStats",
    "UpdateResult",
]
