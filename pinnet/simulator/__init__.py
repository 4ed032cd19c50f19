"""LiDAR world simulator: procedural worlds, sensor profiles, fleet trajectories, ray casting."""

from .fleet import SimulationConfig, plan_fleet, simulate
from .sensors import SENSORS, SensorProfile, sensor_profile
from .styles import STYLES
from .world import World

__all__ = ["SENSORS", "STYLES", "SensorProfile", "SimulationConfig", "World", "plan_fleet", "sensor_profile",
           "simulate"]
