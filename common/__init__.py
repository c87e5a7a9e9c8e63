"""Shared by the drone agent and the ground station: the wire (report, keys), geodesy, Zenoh set-up, errors."""

__version__ = "0.2.0"
