"""Body model: joint types, segments, the immutable Body, the TOML spec and forward kinematics."""

from .body import Body, Segment
from .joints import JOINT_TYPES, Joint
from .kinematics import Kinematics, forward
from .spec import BUILTIN_MODELS, ModelSpec, SpecError, load_spec, parse_spec

__all__ = [
    "BUILTIN_MODELS", "Body", "JOINT_TYPES", "Joint", "Kinematics", "ModelSpec", "Segment", "SpecError",
    "forward", "load_spec", "parse_spec",
]
