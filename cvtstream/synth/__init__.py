"""Simulated fleets: a procedural town driven many times, written as real ROS 2 MCAP logs.

``write_fleet(out, FleetConfig(sessions=3, scans_per_session=200, sensor="hdl32e"))`` (or
``cvtstream synth``) writes one log per session. The pieces, lowest first: ``scene``
(primitives), ``town`` (the generated town and how it changes between sessions), ``sensors``
(LiDAR models and their drivers' point layouts), ``raycast`` (one sweep), ``motion`` (paths,
speed, odometry), ``routes`` (how sessions revisit each other), ``fleet`` (the logs). The
realistic world (``FleetConfig(world="realistic")``) adds ``streetscape`` (facades, gardens,
road works), ``traffic`` (moving vehicles and people) and ``vehicle`` (each session's sensor
mount and the recording car's own body).
"""

from cvtstream.synth.fleet import (
    GROUND_TRUTH_TOPIC,
    WORLDS,
    FleetConfig,
    SessionLog,
    World,
    write_fleet,
)
from cvtstream.synth.routes import KINDS, session_kind
from cvtstream.synth.sensors import SensorModel, sensor, sensors

__all__ = [
    "GROUND_TRUTH_TOPIC",
    "KINDS",
    "WORLDS",
    "FleetConfig",
    "SensorModel",
    "SessionLog",
    "World",
    "sensor",
    "sensors",
    "session_kind",
    "write_fleet",
]
