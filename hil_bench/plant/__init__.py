"""The TWPTR plant: rigid-body dynamics, motors and H-bridge, sensors, disturbances."""

from hil_bench.plant.plant import Plant, PlantParams, SensorFrame

__all__ = ["Plant", "PlantParams", "SensorFrame"]
