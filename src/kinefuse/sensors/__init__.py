"""Sensor models: one file per type behind one interface (``base.Sensor``)."""

from .accel import Accel
from .base import DerivativeError, FrameState, Jacobian, Sensor, check_derivatives, numerical_jacobian
from .goniometer import Goniometer
from .gyro import Gyro
from .magnetometer import Magnetometer
from .marker import Marker
from .orientation import Orientation
from .pose import Pose
from .registry import SENSOR_TYPES, Model, build_model, load_model, register_sensor_type

__all__ = [
    "Accel", "DerivativeError", "FrameState", "Goniometer", "Gyro", "Jacobian", "Magnetometer", "Marker",
    "Model", "Orientation", "Pose", "SENSOR_TYPES", "Sensor", "build_model", "check_derivatives", "load_model",
    "numerical_jacobian", "register_sensor_type",
]
