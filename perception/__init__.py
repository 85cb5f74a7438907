"""Obstacle tracks: Kalman filter, trajectory class selection and horizon prediction."""
