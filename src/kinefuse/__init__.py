"""kinefuse: estimate multi-joint movement from any mix of sensors, with honest error bars.

Conventions (the contract is FORMATS.md): SI units (m, s, rad, m/s², rad/s); time is axis 0 of every array;
quaternions are ``(w, x, y, z)``, unit norm, Hamilton product, ``q`` and ``-q`` the same rotation; a segment's
orientation ``R_world_segment`` maps segment-frame vectors to the world; rotation vectors are axis times
angle; Euler sequences are intrinsic; world Z is up and gravity ``[0, 0, -9.81]`` unless the model says
otherwise.
"""

from .api import Result, estimate, load_model
from .model import Body, SpecError, forward, load_spec
from .sensors import Model, Sensor, check_derivatives, register_sensor_type

__version__ = "0.1.0"
__all__ = ["Body", "Model", "Result", "Sensor", "SpecError", "check_derivatives", "estimate", "forward",
           "load_model", "load_spec", "register_sensor_type", "__version__"]
